"""Exact analytic depth for worlds made of vertical prisms on a flat floor, fast enough for training.

Why: `mujoco.mj_multiRay` at the training resolution costs about 0.7 ms per frame, more than the whole step
budget (2,000 steps/s on one core). Our worlds are special: everything stands on the floor and is a vertical
prism (cylinders for obstacles and pedestrians, axis-aligned thin boxes for walls), plus one upright cone for
the target. All rays of one image column share the same horizontal direction, so an object's vertical face is
met by every ray of that column at the same z-depth; the row only decides whether the ray passes over or under
it. The work is therefore a small 2-D problem per column (objects x columns) plus one cheap pass that paints
each column as a few constant runs, instead of a 3-D ray test per pixel and object.

Camera convention (the same as the simulator's depth camera and `mj_multiRay` with unnormalised directions):
optical axis (cos yaw, sin yaw, 0), image right (sin yaw, -cos yaw, 0), image down (0, 0, -1); pixel (r, c) has
the camera-frame ray (u[c], v[r], 1), and the reported depth is the ray parameter t of that unnormalised ray,
which is the z-depth.

`mj_multiRay` stays the reference: `prism_scene_mjcf` + `render_depth_mujoco` build and render the same scene
(the cone as a many-faceted mesh), and the tests check that both agree.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

_KEY_FLOOR = 1e30
"""Z-order key of the floor run: behind every object (an object that covers a row is always hit first)."""
_KEY_BACKGROUND = 1e300
"""Z-order key of the 'nothing' run: behind the floor, ahead of the inf of slots that miss the column."""
_TINY = 1e-300


@dataclass
class TargetCone:
    """The target: an upright right-circular cone standing on the floor, apex up."""

    base_xy: np.ndarray
    radius: float
    height: float
    label: int


def _f64(values, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).reshape((-1, *shape_tail)))


@dataclass
class PrismScene:
    """Everything the depth camera can see, as plain arrays the simulator updates in place each step.

    Moving an obstacle is `scene.cyl_xy[i] = (x, y)`; no rebuild is needed. The camera must not be inside a
    prism (it may be above a low one). Labels are small positive integers chosen by the caller (0 means
    "nothing hit" in the output); they must fit in int8.
    """

    cyl_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_height: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    box_min: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    box_max: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    box_height: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    cone: TargetCone | None = None
    floor_label: int | None = 1
    """Label of the floor plane z = 0, or None for no floor."""

    def __post_init__(self) -> None:
        self.cyl_xy = _f64(self.cyl_xy, (2,))
        self.cyl_radius = _f64(self.cyl_radius)
        self.cyl_height = _f64(self.cyl_height)
        self.cyl_label = np.ascontiguousarray(np.asarray(self.cyl_label, dtype=np.int8).reshape(-1))
        self.box_min = _f64(self.box_min, (2,))
        self.box_max = _f64(self.box_max, (2,))
        self.box_height = _f64(self.box_height)
        self.box_label = np.ascontiguousarray(np.asarray(self.box_label, dtype=np.int8).reshape(-1))
        n, m = len(self.cyl_xy), len(self.box_min)
        if not (len(self.cyl_radius) == len(self.cyl_height) == len(self.cyl_label) == n):
            raise ValueError("cylinder arrays must all have the same length")
        if not (len(self.box_max) == len(self.box_height) == len(self.box_label) == m):
            raise ValueError("box arrays must all have the same length")
        if self.cone is not None:
            self.cone.base_xy = np.asarray(self.cone.base_xy, dtype=np.float64).reshape(2)


@dataclass
class DepthFrame:
    """One rendered frame.

    depth: (H, W) float32 z-depth in metres, np.inf where nothing is hit within max_range.
    label: (H, W) int8 label of the surface hit, 0 where nothing is hit.
    target_pixels_visible: cone pixels actually seen; target_pixels_unoccluded: cone pixels there would be if
    nothing else existed (the ratio is the target's visible fraction).
    cylinder_index: (H, W) int16 index of the cylinder hit, -1 elsewhere; only when asked for (with_index).
    """

    depth: np.ndarray
    label: np.ndarray
    target_pixels_visible: int
    target_pixels_unoccluded: int
    cylinder_index: np.ndarray | None = None


def pinhole_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, ...]:
    """Per-column u and per-row v of the camera-frame rays (u, v, 1) through pixel centres."""
    u = (np.arange(width) + 0.5 - cx) / fx
    v = (np.arange(height) + 0.5 - cy) / fy
    return u, v


def _cylinder_spans(scene: PrismScene, cam_x: float, cam_y: float, dx, dy, dd) -> tuple[np.ndarray, ...]:
    """(W, N) ray parameters where each column's horizontal ray enters and leaves each cylinder's footprint."""
    rel_x = scene.cyl_xy[:, 0] - cam_x
    rel_y = scene.cyl_xy[:, 1] - cam_y
    c = rel_x * rel_x + rel_y * rel_y - scene.cyl_radius * scene.cyl_radius
    b = np.multiply.outer(dx, rel_x)
    b += np.multiply.outer(dy, rel_y)
    disc = b * b
    disc -= np.multiply.outer(dd, c)
    hit = disc >= 0.0
    np.sqrt(disc, out=disc, where=hit)
    far_num = np.add(b, disc, out=b)  # = dd * t_out; > 0 iff the footprint is (partly) ahead
    hit &= far_num > 0.0
    far_num[~hit] = 1.0
    t_in = np.divide(c, far_num)  # stable form of (b - sqrt(disc)) / dd; negative if the camera is over it
    t_out = far_num / dd[:, None]
    return t_in, t_out, hit


def _box_spans(scene: PrismScene, cam_x: float, cam_y: float, inv_dx, inv_dy) -> tuple[np.ndarray, ...]:
    """(W, M) slab-test entry and exit parameters of each column's horizontal ray into each box footprint."""
    tx0 = np.multiply.outer(inv_dx, scene.box_min[:, 0] - cam_x)
    tx1 = np.multiply.outer(inv_dx, scene.box_max[:, 0] - cam_x)
    ty0 = np.multiply.outer(inv_dy, scene.box_min[:, 1] - cam_y)
    ty1 = np.multiply.outer(inv_dy, scene.box_max[:, 1] - cam_y)
    t_in = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    t_out = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    hit = (t_in <= t_out) & (t_out > 0.0)
    return t_in, t_out, hit


def render_depth(
    scene: PrismScene,
    cam_xyz,
    cam_yaw: float,
    u: np.ndarray,
    v: np.ndarray,
    max_range: float,
    with_index: bool = False,
) -> DepthFrame:
    """Exact z-depth and labels of the scene seen from a level pinhole camera (see the module docstring).

    u (W,) and v (H,) are the camera-frame ray slopes (`pinhole_rays`); v must be increasing. The camera must
    be above the floor (cam_z > 0). Hits beyond max_range count as nothing.
    """
    cam_x, cam_y, cam_z = float(cam_xyz[0]), float(cam_xyz[1]), float(cam_xyz[2])
    width, height = len(u), len(v)
    cos_yaw, sin_yaw = math.cos(cam_yaw), math.sin(cam_yaw)
    # Horizontal world direction of every column's rays, and its squared length (1 + u^2).
    dx = cos_yaw + sin_yaw * u
    dy = sin_yaw - cos_yaw * u
    dd = 1.0 + u * u

    n_cyl, n_box = len(scene.cyl_xy), len(scene.box_min)
    spans = []
    if n_cyl:
        spans.append(_cylinder_spans(scene, cam_x, cam_y, dx, dy, dd))
    if n_box:
        with np.errstate(divide="ignore"):
            inv_dx = 1.0 / dx
            inv_dy = 1.0 / dy
        spans.append(_box_spans(scene, cam_x, cam_y, inv_dx, inv_dy))
    if len(spans) == 2:
        t_in = np.concatenate((spans[0][0], spans[1][0]), axis=1)
        t_out = np.concatenate((spans[0][1], spans[1][1]), axis=1)
        hit = np.concatenate((spans[0][2], spans[1][2]), axis=1)
        obj_height = np.concatenate((scene.cyl_height, scene.box_height))
        obj_label = np.concatenate((scene.cyl_label, scene.box_label))
    elif spans:
        t_in, t_out, hit = spans[0]
        obj_height, obj_label = (
            (scene.cyl_height, scene.cyl_label) if n_cyl else (scene.box_height, scene.box_label)
        )
    else:
        t_in = t_out = np.zeros((width, 0))
        hit = np.zeros((width, 0), bool)
        obj_height, obj_label = scene.cyl_height, scene.cyl_label
    np.maximum(t_in, _TINY, out=t_in)  # camera standing over a low prism: its top starts right here
    hit &= t_in <= max_range

    # Objects no column sees cost nothing further.
    seen = hit.any(axis=0)
    obj_index = np.flatnonzero(seen)
    if len(obj_index) < len(seen):
        t_in, t_out, hit = t_in[:, obj_index], t_out[:, obj_index], hit[:, obj_index]
        obj_height, obj_label = obj_height[obj_index], obj_label[obj_index]
    n_obj = len(obj_index)

    # Per (column, object): the rows whose rays hit it form one run [row_top, row_bottom). Bottom: the ray
    # still above the floor where it enters (v <= cam_z / t_in). Top: below the top where it enters, or, for
    # a camera above the top, descending onto the top cap before it leaves (v >= (cam_z - h) / t_far).
    over = cam_z - obj_height
    top_offset = np.maximum(over, 0.0)
    t_far = np.where(over > 0.0, np.minimum(t_out, max_range), t_in)
    n_slot = n_obj + 2
    row_top = np.empty((width, n_slot), np.int64)
    row_bottom = np.empty((width, n_slot), np.int64)
    row_top[:, :n_obj] = np.searchsorted(v, over / t_far)
    row_bottom[:, :n_obj] = np.searchsorted(v, cam_z / t_in, side="right")
    # Two extra slots per column: the floor (rows whose ray meets z = 0 within range) and 'nothing'.
    floor_row = np.searchsorted(v, cam_z / max_range) if scene.floor_label is not None else height
    row_top[:, n_obj] = floor_row
    row_top[:, n_obj + 1] = 0
    row_bottom[:, n_obj:] = height
    key = np.empty((width, n_slot))
    key[:, :n_obj] = np.where(hit, t_in, np.inf)
    key[:, n_obj] = _KEY_FLOOR
    key[:, n_obj + 1] = _KEY_BACKGROUND
    slot_t = np.empty((width, n_slot))
    slot_t[:, :n_obj] = t_in
    slot_t[:, n_obj] = 0.0
    slot_t[:, n_obj + 1] = np.inf
    slot_offset = np.empty(n_slot)
    slot_offset[:n_obj] = top_offset
    slot_offset[n_obj:] = (cam_z, 0.0)
    slot_label = np.empty(n_slot, np.int8)
    slot_label[:n_obj] = obj_label
    slot_label[n_obj:] = (scene.floor_label or 0, 0)

    # Cut each column at every run boundary; in each piece the nearest covering slot is what is seen.
    bounds = np.concatenate((row_top, row_bottom), axis=1)
    bounds.sort(axis=1)
    starts, ends = bounds[:, :-1], bounds[:, 1:]
    covers = row_top[:, None, :] <= starts[:, :, None]
    covers &= row_bottom[:, None, :] >= ends[:, :, None]
    piece_key = np.where(covers, key[:, None, :], np.inf)
    winner = piece_key.argmin(axis=2)  # (W, pieces) slot index
    flat_winner = winner + (np.arange(width) * n_slot)[:, None]
    counts = (ends - starts).ravel()
    # Paint: per pixel depth = max(t_side, offset / v) covers sides (offset 0), top caps and the floor.
    col_t = np.repeat(slot_t.ravel()[flat_winner].ravel(), counts).reshape(width, height)
    col_offset = np.repeat(slot_offset[winner].ravel(), counts).reshape(width, height)
    col_label = np.repeat(slot_label[winner].ravel(), counts).reshape(width, height)
    inv_v = np.zeros(height)
    np.divide(1.0, v, out=inv_v, where=v > _TINY)
    col_offset *= inv_v
    depth = np.empty((height, width), np.float32)
    np.maximum(col_t, col_offset, out=depth.T)
    label = np.ascontiguousarray(col_label.T)
    cylinder_index = None
    if with_index:
        slot_cyl = np.full(n_slot, -1, np.int16)
        is_cyl = obj_index < n_cyl
        slot_cyl[:n_obj][is_cyl] = obj_index[is_cyl]
        cylinder_index = np.ascontiguousarray(
            np.repeat(slot_cyl[winner].ravel(), counts).reshape(width, height).T
        )

    visible = unoccluded = 0
    if scene.cone is not None:
        visible, unoccluded = _paint_cone(
            scene.cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, u, v, dx, dy, dd, max_range, depth, label,
            cylinder_index,
        )
    return DepthFrame(depth, label, visible, unoccluded, cylinder_index)


def _cone_block(cone: TargetCone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, u, v, max_range):
    """Image rows and columns that can contain the cone, from its bounding cylinder (scalar maths)."""
    width, height = len(u), len(v)
    rel_x, rel_y = cone.base_xy[0] - cam_x, cone.base_xy[1] - cam_y
    dist = math.hypot(rel_x, rel_y)
    if dist <= cone.radius * 1.0001:
        return 0, height, 0, width
    # Column c looks along bearing yaw - atan(u_c); the footprint spans bearing +- asin(R / dist).
    fwd = rel_x * cos_yaw + rel_y * sin_yaw
    side = rel_x * sin_yaw - rel_y * cos_yaw  # along image right
    if fwd <= -cone.radius:
        return 0, 0, 0, 0
    half = math.asin(cone.radius / dist)
    centre = math.atan2(side, fwd)  # angle of the cone centre to the right of the optical axis
    lo, hi = centre - half, centre + half
    col0 = 0 if lo <= -math.pi / 2 else int(np.searchsorted(u, math.tan(lo)))
    col1 = width if hi >= math.pi / 2 else int(np.searchsorted(u, math.tan(hi), side="right"))
    if col1 <= col0:
        return 0, 0, 0, 0
    u_max = max(abs(float(u[col0])), abs(float(u[col1 - 1])))
    t_min = max(dist - cone.radius, 0.0) / math.sqrt(1.0 + u_max * u_max)
    t_max = min(dist + cone.radius, max_range)
    if t_min > max_range:
        return 0, 0, 0, 0
    over = cam_z - cone.height
    v_lo = over / (t_max if over > 0 else max(t_min, _TINY))
    v_hi = cam_z / max(t_min, _TINY)
    row0 = int(np.searchsorted(v, v_lo))
    row1 = int(np.searchsorted(v, v_hi, side="right"))
    return row0, row1, col0, col1


def _paint_cone(cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, u, v, dx, dy, dd, max_range, depth, label, index):
    """Ray-cone intersection in the cone's image block; writes the pixels where the cone is nearest."""
    row0, row1, col0, col1 = _cone_block(cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, u, v, max_range)
    if row1 <= row0 or col1 <= col0:
        return 0, 0
    # Surface: horizontal distance to the axis = k (H - z), 0 <= z <= H, with k = R / H. Along the ray
    # (horizontal q0 + t d, height cam_z - v t) this is A t^2 + 2 B t + C = 0 on the lower nappe.
    k2 = (cone.radius / cone.height) ** 2
    q0x, q0y = cam_x - cone.base_xy[0], cam_y - cone.base_xy[1]
    w0 = cone.height - cam_z
    vs = v[row0:row1, None]
    a = dd[col0:col1] - k2 * vs * vs
    b = (q0x * dx[col0:col1] + q0y * dy[col0:col1]) - (k2 * w0) * vs
    c = q0x * q0x + q0y * q0y - k2 * w0 * w0
    disc = b * b - a * c
    real = disc >= 0.0
    sq = np.sqrt(np.where(real, disc, 0.0))
    q = -(b + np.copysign(sq, b))  # numerically stable pair of roots q / a and c / q
    with np.errstate(divide="ignore", invalid="ignore"):
        roots = np.stack((q / a, c / q))
    z = cam_z - vs * roots
    ok = real & (roots > 0.0) & (roots <= max_range) & (z >= 0.0) & (z <= cone.height)
    t_cone = np.where(ok, roots, np.inf).min(axis=0)
    on_cone = t_cone < np.inf
    block = depth[row0:row1, col0:col1]
    nearest = on_cone & (t_cone < block)
    block[nearest] = t_cone[nearest]
    label[row0:row1, col0:col1][nearest] = cone.label
    if index is not None:
        index[row0:row1, col0:col1][nearest] = -1
    return int(np.count_nonzero(nearest)), int(np.count_nonzero(on_cone))


# --- Reference: the same scene in MuJoCo, rendered by mj_multiRay -------------------------------------------


def prism_scene_mjcf(scene: PrismScene, cone_facets: int = 64) -> tuple[str, np.ndarray]:
    """MJCF of the scene (the cone as a mesh with cone_facets side facets) and the label of each geom id."""
    geoms, labels = [], []
    if scene.floor_label is not None:
        geoms.append('<geom type="plane" size="0 0 1"/>')
        labels.append(scene.floor_label)
    for (x, y), r, h, lab in zip(scene.cyl_xy, scene.cyl_radius, scene.cyl_height, scene.cyl_label, strict=True):
        geoms.append(f'<geom type="cylinder" size="{_num(r)} {_num(h / 2)}" pos="{_num(x)} {_num(y)} {_num(h / 2)}"/>')
        labels.append(lab)
    for lo, hi, h, lab in zip(scene.box_min, scene.box_max, scene.box_height, scene.box_label, strict=True):
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        geoms.append(
            f'<geom type="box" size="{_num(half[0])} {_num(half[1])} {_num(h / 2)}" '
            f'pos="{_num(centre[0])} {_num(centre[1])} {_num(h / 2)}"/>'
        )
        labels.append(lab)
    asset = ""
    if scene.cone is not None:
        cone = scene.cone
        angles = 2 * np.pi * np.arange(cone_facets) / cone_facets
        ring = [(cone.radius * math.cos(a), cone.radius * math.sin(a), 0.0) for a in angles]
        vertices = " ".join(f"{_num(x)} {_num(y)} {_num(z)}" for x, y, z in [(0.0, 0.0, cone.height), *ring])
        asset = f'<asset><mesh name="target_cone" vertex="{vertices}"/></asset>'
        # The compiler re-centres mesh vertices on the mesh's centre of mass and moves the geom to match, so
        # the mesh ends up where its vertices say, relative to the geom's position.
        geoms.append(f'<geom type="mesh" mesh="target_cone" pos="{_num(cone.base_xy[0])} {_num(cone.base_xy[1])} 0"/>')
        labels.append(cone.label)
    xml = f"<mujoco>{asset}<worldbody>{''.join(geoms)}</worldbody></mujoco>"
    return xml, np.asarray(labels, np.int8)


def _num(x) -> str:
    return f"{float(x):.17g}"


def camera_ray_directions(cam_yaw: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(H*W, 3) world directions of the unnormalised pixel rays, row-major, as mj_multiRay wants them."""
    cos_yaw, sin_yaw = math.cos(cam_yaw), math.sin(cam_yaw)
    vec = np.empty((len(v), len(u), 3))
    vec[..., 0] = cos_yaw + sin_yaw * u
    vec[..., 1] = sin_yaw - cos_yaw * u
    vec[..., 2] = -v[:, None]
    return vec.reshape(-1, 3)


def render_depth_mujoco(model, data, geom_label: np.ndarray, cam_xyz, cam_yaw: float, u, v, max_range: float):
    """Reference depth (H, W) float64 (inf = nothing within max_range) and labels, by one mj_multiRay call."""
    import mujoco

    vec = camera_ray_directions(cam_yaw, u, v)
    n = len(vec)
    geom_id = np.zeros(n, np.int32)
    dist = np.zeros(n)
    mujoco.mj_multiRay(
        model, data, np.asarray(cam_xyz, np.float64), vec.ravel(), None, 1, -1, geom_id, dist, None, n, 1e9
    )
    miss = (geom_id < 0) | (dist > max_range)
    depth = np.where(miss, np.inf, dist).reshape(len(v), len(u))
    label = np.where(miss, 0, geom_label[np.maximum(geom_id, 0)]).astype(np.int8).reshape(len(v), len(u))
    return depth, label
