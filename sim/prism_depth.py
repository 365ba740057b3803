"""Exact analytic depth for worlds made of vertical prisms on a flat floor, fast enough for training.

Why: `mujoco.mj_multiRay` at the training resolution costs about 0.7 ms per frame, more than the whole step
budget (2,000 steps/s on one core). Our worlds are special: everything stands on the floor and is a vertical
prism (cylinders for obstacles and pedestrians, axis-aligned thin boxes for walls), plus one upright cone for
the target. All rays of one image column share the same horizontal direction, so an object's vertical face is
met by every ray of that column at the same z-depth; the row only decides whether the ray passes over or under
it. The work is therefore a small 2-D problem (objects x columns), after which each column is painted as a
few constant runs with one `np.repeat`, instead of a 3-D ray test per pixel and object. The cone, whose depth
varies per pixel, is solved exactly (a quadratic per pixel) but only inside its small image block.

Camera convention (the simulator's depth camera, and `mj_multiRay` with unnormalised directions): optical axis
(cos yaw, sin yaw, 0), image right (sin yaw, -cos yaw, 0), image down (0, 0, -1); pixel (r, c) has the
camera-frame ray (u[c], v[r], 1), and the reported depth is the ray parameter t of that unnormalised ray,
which is the z-depth.

`mj_multiRay` stays the reference: `MujocoReference` builds the same scene in MuJoCo (the cone as a
many-faceted mesh) and renders it; the tests check that both agree and `bench_prism_depth` times both.

Speed notes (numpy at these sizes is bound by its ~0.5-1 us per call, so the code counts calls): arrays are
(objects, columns) so broadcasts run along the long axis and outer products are rank-1 matmuls; a column's
objects are sorted once and its picture is read off the sorted order, so the only per-pixel work is the
final repeat, the floor's min and a transpose (cv2's, cache-blocked, for 848 x 480); per-camera constants
and the run buffers are kept by CameraRays. About 0.1 ms per 48 x 80 frame where mj_multiRay takes 0.7 ms
(see bench_prism_depth).

Three painters, all exact: _paint_below_tops when the camera is below every prism top (the robot's 0.2 m
camera in all our worlds); _paint_with_caps when it sees some tops; _paint_general (cutting every column at
all run boundaries, slower) when a low prism's footprint overlaps another's along a ray.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from robot.platform import CAMERA_HEIGHT_M

_TINY = 1e-300
_INF = math.inf
_SEARCH_MAX = 400
"""Up to this many queries one np.searchsorted call beats the closed-form row count (several calls)."""


@dataclass
class TargetCone:
    """The target: an upright right-circular cone standing on the floor, apex up."""

    base_xy: np.ndarray
    radius: float
    height: float
    label: int


def _f64(values, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).reshape((-1, *shape_tail)))


def _i8(values) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values, dtype=np.int8).reshape(-1))


@dataclass
class PrismScene:
    """Everything the depth camera can see, as plain arrays the simulator updates in place each step.

    Moving an obstacle is `scene.cyl_xy[i] = (x, y)`; nothing needs rebuilding. Update the arrays in place
    (`scene.cyl_height[:] = ...`), never rebind them: the heights, the labels and the box corners are views
    into shared arrays (one array of heights for all prisms, ...), so no frame has to concatenate them. The
    number of cylinders and boxes is fixed per scene (make a new scene for a new layout). The camera must not
    be inside a prism (it may be above a low one). Labels are caller-chosen int8 values, 0 reserved for
    "nothing hit".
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
        self.cyl_label = _i8(self.cyl_label)
        self.box_min = _f64(self.box_min, (2,))
        self.box_max = _f64(self.box_max, (2,))
        self.box_height = _f64(self.box_height)
        self.box_label = _i8(self.box_label)
        n, m = len(self.cyl_xy), len(self.box_min)
        if not (len(self.cyl_radius) == len(self.cyl_height) == len(self.cyl_label) == n):
            raise ValueError("cylinder arrays must all have the same length")
        if not (len(self.box_max) == len(self.box_height) == len(self.box_label) == m):
            raise ValueError("box arrays must all have the same length")
        if self.cone is not None:
            self.cone.base_xy = np.asarray(self.cone.base_xy, dtype=np.float64).reshape(2)
        # One array of heights and one of labels for all prisms, cylinders first; the per-kind fields become
        # views into them, so in-place updates reach both.
        self.prism_height = np.concatenate((self.cyl_height, self.box_height))
        self.prism_label = np.concatenate((self.cyl_label, self.box_label))
        self.cyl_height, self.box_height = self.prism_height[:n], self.prism_height[n:]
        self.cyl_label, self.box_label = self.prism_label[:n], self.prism_label[n:]
        self.box_faces = np.concatenate((self.box_min, self.box_max))  # box_min, box_max: views into it
        self.box_min, self.box_max = self.box_faces[:m], self.box_faces[m:]


@dataclass
class DepthFrame:
    """One rendered frame.

    depth: (H, W) float32 z-depth in metres, np.inf where nothing is hit within max_range.
    label: (H, W) int8 label of the surface hit, 0 where nothing is hit.
    target_pixels_visible: cone pixels actually seen; target_pixels_unoccluded: cone pixels there would be if
    nothing else existed (their ratio is the target's visible fraction).
    cylinder_index: (H, W) int16 index of the cylinder hit, -1 elsewhere; only when asked for (with_index).
    """

    depth: np.ndarray
    label: np.ndarray
    target_pixels_visible: int
    target_pixels_unoccluded: int
    cylinder_index: np.ndarray | None = None


class _Grid:
    """Counting the entries of an increasing 1-D grid below a value; closed form when evenly spaced."""

    def __init__(self, x: np.ndarray) -> None:
        self.x = x
        self.size = len(x)
        step = (x[-1] - x[0]) / (len(x) - 1) if len(x) > 1 else 0.0
        self.uniform = len(x) > 1 and bool(np.allclose(np.diff(x), step, rtol=1e-9, atol=0.0))
        # count(x < q) = ceil((q - x0) / step) = ceil(q * scale + shift), clipped to [0, size].
        self.scale = float(1.0 / step) if self.uniform else 0.0  # Python floats: fast scalar maths
        self.shift = float(-x[0] * self.scale)
        self.first, self.last = float(x[0]), float(x[-1])

    def below(self, q: np.ndarray) -> np.ndarray:
        """count(x < q) per element. One binary-search call for few queries, else the closed form (which
        overwrites q)."""
        if not self.uniform or q.size < _SEARCH_MAX:
            return self.x.searchsorted(q)
        q *= self.scale
        q += self.shift
        np.maximum(np.ceil(q, out=q), 0.0, out=q)
        return np.minimum(q, self.size, out=q).astype(np.int64)

    def upto(self, q: np.ndarray) -> np.ndarray:
        """count(x <= q) per element (like below)."""
        if not self.uniform or q.size < _SEARCH_MAX:
            return self.x.searchsorted(q, side="right")
        q *= self.scale
        q += self.shift + 1.0
        np.maximum(np.floor(q, out=q), 0.0, out=q)
        return np.minimum(q, self.size, out=q).astype(np.int64)

    def below_scalar(self, q: float) -> int:
        x = q * self.scale + self.shift
        if not self.uniform or not math.isfinite(x):
            return int(np.searchsorted(self.x, q))
        return min(max(math.ceil(x), 0), self.size)

    def upto_scalar(self, q: float) -> int:
        x = q * self.scale + self.shift
        if not self.uniform or not math.isfinite(x):
            return int(np.searchsorted(self.x, q, side="right"))
        return min(max(math.floor(x) + 1, 0), self.size)


class CameraRays:
    """The pixel rays (u[c], v[r], 1) of a camera, with what every frame reuses. Build once per camera.

    Not thread-safe: it keeps scratch buffers (one CameraRays per thread).
    """

    def __init__(self, u: np.ndarray, v: np.ndarray) -> None:
        self.u = np.ascontiguousarray(u, dtype=np.float64)
        self.v = np.ascontiguousarray(v, dtype=np.float64)
        if self.u.ndim != 1 or self.v.ndim != 1 or not len(self.u) or not len(self.v):
            raise ValueError("u and v must be non-empty 1-D arrays")
        if np.any(np.diff(self.u) <= 0) or np.any(np.diff(self.v) <= 0):
            raise ValueError("u and v must be strictly increasing (columns left to right, rows top down)")
        self.width, self.height = len(self.u), len(self.v)
        self.dd = 1.0 + self.u * self.u  # squared length of each column's horizontal direction
        self.dd_row = self.dd[None, :]
        self.v2 = self.v * self.v
        self.inv_v = np.full(self.height, _INF)  # 1 / v for rays going down, inf for the others
        down = self.v > 0
        self.inv_v[down] = 1.0 / self.v[down]
        self.inv_v_down = np.where(down, self.inv_v, 0.0)  # 1 / v for rays going down, 0 for the others
        self.ones = np.ones(self.width)
        self.column = np.arange(self.width)
        self.u_list = self.u.tolist()
        self.one_u = np.stack((self.ones, self.u))  # (2, W): dirs = rotation @ one_u
        self.rows = _Grid(self.v)
        # Without a row at (or rounding-close to) v = 0, a column that misses everything (t = inf) gets its
        # nearest object's top row count(v < -0) equal to its floor line count(v <= 0): an empty run, no
        # special case needed.
        self.zero_row = bool(np.any(np.abs(self.v) < 1e-9))
        self.columns = _Grid(self.u)
        self._scratch: dict[tuple, tuple[np.ndarray | None, ...]] = {}
        self._profile_key: tuple[float, int] | None = None
        self._profile = self.inv_v
        self._cone_key: tuple[float, float, float, float] | None = None
        self._cone_rows: tuple[np.ndarray, ...] = ()

    @classmethod
    def pinhole(cls, width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> CameraRays:
        """Rays through the pixel centres of a pinhole camera: u = (c + 0.5 - cx) / fx, v likewise."""
        return cls((np.arange(width) + 0.5 - cx) / fx, (np.arange(height) + 0.5 - cy) / fy)

    def floor_profile(self, cam_z: float, floor_row: int) -> np.ndarray:
        """Per row (float32): the floor's depth cam_z / v on rows that meet it within range, inf on the others.
        Kept for the last camera height (constant in training)."""
        if self._profile_key != (cam_z, floor_row):
            profile = np.multiply(cam_z, self.inv_v, dtype=np.float32)
            profile[:floor_row] = _INF
            self._profile, self._profile_key = profile, (cam_z, floor_row)
        return self._profile

    def cone_rows(
        self, cam_z: float, radius: float, height: float, max_range: float
    ) -> tuple[np.ndarray, ...]:
        """Per-row (H, 1) terms of the ray-cone quadratic, k^2 v^2 and k^2 w0 v (k = R / H, w0 = H - cam_z),
        and the ray parameters [t_min, t_max] between which the ray is above the floor, below the apex height
        and within range. Cached for the last arguments (constant in training)."""
        key = (cam_z, radius, height, max_range)
        if self._cone_key != key:
            v = self.v
            down, up = v > 0, v < 0
            w0 = height - cam_z
            k2 = (radius / height) ** 2
            t_min = np.zeros(self.height)
            t_min[down] = np.maximum(-w0 / v[down], 0.0)  # below the apex height from t_min on
            t_max = np.full(self.height, float(max_range) if w0 >= 0 else -1.0)  # v = 0: z stays cam_z
            t_max[down] = np.minimum(cam_z / v[down], max_range)  # above the floor until t_max
            t_max[up] = np.minimum(w0 / -v[up], max_range)  # below the apex height until t_max
            rows = (k2 * self.v2, (k2 * w0) * v, t_min, t_max)
            self._cone_rows, self._cone_key = tuple(x[:, None] for x in rows), key
        return self._cone_rows

    def run_buffers(self, n_obj: int, floor_label: int, with_index: bool) -> tuple[np.ndarray | None, ...]:
        """Per-column run arrays (see _paint_below_tops) whose constant entries are set once, reused."""
        key = (n_obj, floor_label, with_index)
        buffers = self._scratch.get(key)
        if buffers is None:
            width, n = self.width, n_obj
            bounds = np.zeros((width, n + 4), np.int64)
            bounds[:, n + 3] = self.height
            run_t = np.full((width, n + 3), _INF, np.float32)
            run_label = np.zeros((width, n + 3), np.int8)
            run_label[:, n + 2] = floor_label
            run_index = np.full((width, n + 3), -1, np.int16) if with_index else None
            buffers = self._scratch[key] = (bounds, run_t, run_label, run_index)
        return buffers


def _cylinder_entries(scene: PrismScene, cam_xy, dirs, dd, t_in, miss, t_out) -> None:
    """Write, per (cylinder, column), where the column's horizontal ray enters (and, if t_out is given,
    leaves) the footprint, and whether it misses it.

    Solves dd t^2 - 2 b t + c = 0 with b = d . p, c = |p|^2 - r^2 (p: centre from camera): a hit needs a real
    root and the far root ahead. The entry root is taken in the cancellation-free form
    c / (b + sqrt(b^2 - dd c)); it is negative for a camera standing over the footprint.
    """
    rel = scene.cyl_xy - cam_xy
    rel_x, rel_y = rel[:, 0], rel[:, 1]
    c = rel_x * rel_x
    c += rel_y * rel_y
    c -= scene.cyl_radius * scene.cyl_radius
    c = c[:, None]
    b = rel @ dirs
    disc = b * b
    disc -= c @ dd  # outer product as a rank-1 matmul: cheaper than broadcasting at this size
    np.less(disc, 0.0, out=miss)
    np.maximum(disc, 0.0, out=disc)
    far = np.sqrt(disc, out=disc)
    far += b  # dd * t_out
    # A footprint wholly behind (far <= 0, then c > 0) gets t_in = c / 1e-300, beyond any max_range: a miss.
    np.maximum(far, _TINY, out=far)
    np.divide(c, far, out=t_in)
    if t_out is not None:
        np.divide(far, dd, out=t_out)


def _box_entries(scene: PrismScene, cam_xy, dirs, t_in, miss, t_out) -> None:
    """Write the slab-test entry (and exit) parameters of each column's ray into each box footprint, and
    whether it misses it (exit before entry, or behind the camera)."""
    m = len(scene.box_min)
    faces = scene.box_faces - cam_xy  # (2M, 2): the x and y face offsets of every box, from the camera
    if 0.0 in dirs:  # a column parallel to an axis: 1 / 1e-300 keeps the slab test finite (no NaN)
        dirs = np.where(dirs == 0.0, _TINY, dirs)
    inv = 1.0 / dirs
    at_x = faces[:, :1] * inv[0]
    at_y = faces[:, 1:] * inv[1]
    x0, x1, y0, y1 = at_x[:m], at_x[m:], at_y[:m], at_y[m:]
    enter = np.maximum(np.minimum(x0, x1), np.minimum(y0, y1), out=t_in)
    leave = np.minimum(np.maximum(x0, x1, out=x0), np.maximum(y0, y1, out=y0), out=x1)
    np.less(leave, np.maximum(enter, _TINY, out=y1), out=miss)
    if t_out is not None:
        t_out[...] = leave


def render_depth(
    scene: PrismScene,
    cam_xyz,
    cam_yaw: float,
    rays: CameraRays,
    max_range: float,
    with_index: bool = False,
) -> DepthFrame:
    """Exact z-depth and labels of the scene seen from a level pinhole camera (see the module docstring).

    cam_xyz: camera centre (world m); cam_yaw: heading of the optical axis (rad); rays: the camera's pixel
    rays, built once (CameraRays.pinhole). The camera must be above the floor (cam_z > 0) and outside every
    prism. Hits beyond max_range count as nothing (depth inf, label 0). with_index also returns which
    cylinder each pixel shows (a few us more).
    """
    cam_x, cam_y, cam_z = float(cam_xyz[0]), float(cam_xyz[1]), float(cam_xyz[2])
    cam_xy = np.array((cam_x, cam_y))
    cos_yaw, sin_yaw = math.cos(cam_yaw), math.sin(cam_yaw)
    # Horizontal world direction of every column's rays (2, W): forward + u * right.
    dirs = np.array(((cos_yaw, sin_yaw), (sin_yaw, -cos_yaw))) @ rays.one_u

    n_cyl, n_box = len(scene.cyl_xy), len(scene.box_min)
    n_all = n_cyl + n_box
    obj_height = scene.prism_height
    # Top caps can only be seen from above them; the usual camera is below every top.
    see_caps = n_all > 0 and cam_z > np.minimum.reduce(obj_height)
    t_in = np.empty((n_all, rays.width))
    miss = np.empty((n_all, rays.width), bool)
    t_out = np.empty((n_all, rays.width)) if see_caps else None
    if n_cyl:
        _cylinder_entries(
            scene,
            cam_xy,
            dirs,
            rays.dd_row,
            t_in[:n_cyl],
            miss[:n_cyl],
            None if t_out is None else t_out[:n_cyl],
        )
    if n_box:
        _box_entries(
            scene, cam_xy, dirs, t_in[n_cyl:], miss[n_cyl:], None if t_out is None else t_out[n_cyl:]
        )
    # A camera standing over a low prism sees its top from t = 0; one inside a prism's footprint (a walker or a
    # wall pushed into the lens, which only a collision that has already ended the episode allows) has it
    # at 0 in every column it enters, instead of at a negative entry that breaks the painting's runs.
    np.maximum(t_in, _TINY, out=t_in)
    miss |= t_in > max_range
    t_in[miss] = _INF

    # Objects that no column sees cost nothing further.
    obj_label = scene.prism_label
    obj_index = ((1.0 / t_in) @ rays.ones).nonzero()[0]  # 1 / inf = 0 for misses
    if len(obj_index) < n_all:
        t_in, obj_height, obj_label = t_in[obj_index], obj_height[obj_index], obj_label[obj_index]
        if t_out is not None:
            t_out = t_out[obj_index]
    obj_cyl = np.where(obj_index < n_cyl, obj_index, -1).astype(np.int16) if with_index else None

    floor_row = rays.rows.below_scalar(cam_z / max_range) if scene.floor_label is not None else rays.height
    floor_label = scene.floor_label or 0
    if t_out is None:
        depth, label, index = _paint_below_tops(
            rays, cam_z, t_in, obj_height, obj_label, obj_cyl, floor_row, floor_label
        )
    else:
        painted = _paint_with_caps(
            rays, cam_z, max_range, t_in, t_out, obj_height, obj_label, obj_cyl, floor_row, floor_label
        )
        if painted is None:  # a low prism's footprint overlaps another's along some column
            painted = _paint_general(
                rays,
                cam_z,
                max_range,
                t_in.T,
                t_out.T,
                obj_height,
                obj_label,
                obj_cyl,
                floor_row,
                floor_label,
            )
        depth, label, index = painted

    visible = unoccluded = 0
    if scene.cone is not None:
        visible, unoccluded = _paint_cone(
            scene.cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, rays, dirs, max_range, depth, label, index
        )
    return DepthFrame(depth, label, visible, unoccluded, index)


def _paint_below_tops(rays, cam_z, t_in, obj_height, obj_label, obj_cyl, floor_row, floor_label):
    """The usual case: the camera is below every prism's top, so no top cap can be seen. t_in: (n, W).

    Then each (object, column) run of rows reaches from above the horizon to below it, and the object's floor
    line (its bottom row) moves up with distance. Sorting a column's objects by distance j = 0, 1, ... gives
    the picture directly: with M_j = min(top row of objects 0..j), object j shows on rows [M_j, M_(j-1)), the
    nearest one down to its floor line; the floor (within range) below that, nothing above M_last.
    """
    width, height = rays.width, rays.height
    n = len(t_in)
    bounds, run_t, run_label, run_index = rays.run_buffers(n, floor_label, obj_cyl is not None)
    if n:
        if n > 1:
            order = t_in.argsort(axis=0, kind="stable")
            t_sorted = t_in.ravel()[order * width + rays.column]
        else:
            order = np.zeros((1, width), np.intp)
            t_sorted = t_in
        top = rays.rows.below((cam_z - obj_height).take(order) / t_sorted)
        first_top = np.minimum.accumulate(top, axis=0)
        nearest = t_sorted[0]
        floor_line = rays.rows.upto(cam_z / nearest)
        if rays.zero_row:  # a row with v = 0 exactly: a column that hits nothing must not give it a run
            floor_line = np.where(nearest < _INF, floor_line, first_top[0])
        bounds[:, 1 : n + 1] = first_top[::-1].T
        run_t[:, 1 : n + 1] = t_sorted[::-1].T
        run_label[:, 1 : n + 1] = obj_label.take(order[::-1]).T
        if run_index is not None:
            run_index[:, 1 : n + 1] = obj_cyl.take(order[::-1]).T
    else:
        floor_line = 0
    bounds[:, n + 1] = floor_line
    np.maximum(floor_line, floor_row, out=bounds[:, n + 2])
    counts = (bounds[:, 1:] - bounds[:, :-1]).ravel()

    # The runs are column-major; cv2.transpose is a cache-blocked transpose, several times numpy's at 848x480.
    col_depth = run_t.ravel().repeat(counts).reshape(width, height)
    np.minimum(col_depth, rays.floor_profile(cam_z, floor_row), out=col_depth)
    depth = cv2.transpose(col_depth)
    label = cv2.transpose(run_label.ravel().repeat(counts).reshape(width, height))
    index = None
    if run_index is not None:
        index = cv2.transpose(run_index.ravel().repeat(counts).reshape(width, height))
    return depth, label, index


def _paint_with_caps(
    rays, cam_z, max_range, t_in, t_out, obj_height, obj_label, obj_cyl, floor_row, floor_label
):
    """The camera is above some prism tops (t_in, t_out: (n, W)); None if this method cannot be exact here.

    Object j covers rows [top_j, bottom_j): from where its ray enters below its top, or for a low prism where
    it comes down onto its cap before leaving, to its floor line. Sorted by entry distance, the floor lines
    still move up with distance, so row r shows the first object j* whose top is <= r (M_j = min(top of
    objects 0..j) <= r) if r is above j*'s floor line, and else the floor or nothing: per object, the runs
    [M_j, e_j) object, [e_j, g_j) nothing, [g_j, M_(j-1)) floor (and above M_last nothing or floor, as
    rays there pass over everything). That entry order is the order of the hits
    unless a low prism's footprint overlaps a later one along the ray (its cap can then lie behind the other's
    side): then None, and the caller takes _paint_general.
    """
    width, height = rays.width, rays.height
    n = len(t_in)
    order = t_in.argsort(axis=0, kind="stable")
    flat = order * width + rays.column
    t_sorted, t_leave = t_in.ravel()[flat], t_out.ravel()[flat]
    over = (cam_z - obj_height).take(order)
    low = over > 0.0
    if n > 1:
        low_leave = np.where(low, t_leave, -_INF)
        if (t_sorted[1:] < np.maximum.accumulate(low_leave, axis=0)[:-1]).any():
            return None
    missed = t_sorted == _INF
    # A low prism's cap rows end where its ray leaves the footprint (or at max_range).
    t_far = np.where(low, np.minimum(t_leave, max_range), t_sorted)
    top = rays.rows.below(over / t_far)
    top[missed] = height
    first_top = np.minimum.accumulate(top, axis=0)
    prev_top = np.empty_like(first_top)  # M_(j-1), with M_(-1) = H
    prev_top[0] = height
    prev_top[1:] = first_top[:-1]
    bottom = rays.rows.upto(cam_z / t_sorted)
    end = np.minimum(np.maximum(bottom, first_top), prev_top)
    floor_start = np.minimum(np.maximum(end, floor_row), prev_top)

    # Runs per column: nothing, floor (above every object: rays passing over all of them), then per object
    # (farthest first) object, nothing, floor.
    bounds = np.empty((width, 3 * n + 3), np.int64)
    bounds[:, 0] = 0
    np.minimum(first_top[-1], floor_row, out=bounds[:, 1])
    bounds[:, 2 : 3 * n + 2 : 3] = first_top[::-1].T
    bounds[:, 3 : 3 * n + 2 : 3] = end[::-1].T
    bounds[:, 4 : 3 * n + 2 : 3] = floor_start[::-1].T
    bounds[:, -1] = height
    counts = (bounds[:, 1:] - bounds[:, :-1]).ravel()
    run_t = np.full((width, 3 * n + 2), _INF)
    run_t[:, 2::3] = t_sorted[::-1].T
    run_t[:, 1::3] = 0.0
    run_offset = np.zeros((width, 3 * n + 2))
    run_offset[:, 2::3] = np.maximum(over, 0.0)[::-1].T
    run_offset[:, 1::3] = cam_z
    run_label = np.zeros((width, 3 * n + 2), np.int8)
    run_label[:, 2::3] = obj_label.take(order[::-1]).T
    run_label[:, 1::3] = floor_label
    # depth = max(t_in, offset / v): sides (offset 0), caps (offset cam_z - h) and the floor (t 0, cam_z).
    col_offset = run_offset.ravel().repeat(counts).reshape(width, height)
    col_offset *= rays.inv_v_down
    col_depth = np.maximum(run_t.ravel().repeat(counts).reshape(width, height), col_offset)
    depth = cv2.transpose(col_depth.astype(np.float32))
    label = cv2.transpose(run_label.ravel().repeat(counts).reshape(width, height))
    index = None
    if obj_cyl is not None:
        run_index = np.full((width, 3 * n + 2), -1, np.int16)
        run_index[:, 2::3] = obj_cyl.take(order[::-1]).T
        index = cv2.transpose(run_index.ravel().repeat(counts).reshape(width, height))
    return depth, label, index


def _paint_general(
    rays, cam_z, max_range, t_in, t_out, obj_height, obj_label, obj_cyl, floor_row, floor_label
):
    """Any case, also overlapping footprints seen from above (t_in, t_out: (W, n)); the slow fallback.

    Each (column, object) has a side run [side_top, bottom) at constant depth t_in and a cap run
    [cap_top, side_top) at depth (cam_z - h) / v; the floor is a cap run with offset cam_z. Cutting each column
    at all run boundaries gives pieces; in a piece the nearest side run is a constant T and the nearest cap run
    is O / v for the smallest covering offset O, and each pixel takes min(T, O / v). Exact also where
    footprints overlap, because each run's depth is that object's own first hit along the ray.
    """
    width, height = rays.width, rays.height
    n = t_in.shape[1]
    over = cam_z - obj_height
    t_far = np.where(over > 0.0, np.minimum(t_out, max_range), t_in)
    missed = t_in == _INF
    side_top = rays.rows.below(over / t_in)
    cap_top = rays.rows.below(over / t_far)
    bottom = rays.rows.upto(cam_z / t_in)
    # Cap runs: objects first, the floor last.
    cap_lo = np.empty((width, n + 1))
    cap_lo[:, :n] = cap_top
    cap_lo[:, n] = floor_row
    cap_hi = np.empty((width, n + 1))
    cap_hi[:, :n] = side_top
    cap_hi[:, n] = height
    cap_offset = np.empty((width, n + 1))
    cap_offset[:, :n] = np.where(missed, _INF, np.maximum(over, 0.0))
    cap_offset[:, n] = cam_z
    cap_label = np.append(obj_label, np.int8(floor_label))

    bounds = np.concatenate(
        (side_top, cap_top, bottom, cap_lo[:, n:], np.zeros((width, 1)), cap_hi[:, n:]), axis=1
    )
    bounds.sort(axis=1)
    starts = bounds[:, :-1, None]
    counts = (bounds[:, 1:] - bounds[:, :-1]).astype(np.intp).ravel()
    side_cover = (side_top[:, None, :] <= starts) & (bottom[:, None, :] > starts)
    side_key = np.where(side_cover, t_in[:, None, :], _INF)
    side_pick = side_key.argmin(axis=2)
    side_t = side_key.min(axis=2)
    cap_cover = (cap_lo[:, None, :] <= starts) & (cap_hi[:, None, :] > starts)
    cap_key = np.where(cap_cover, cap_offset[:, None, :], _INF)
    cap_pick = cap_key.argmin(axis=2)
    cap_o = cap_key.min(axis=2)
    side_seen = side_t < _INF
    cap_seen = cap_o < _INF

    px_t = np.repeat(side_t.ravel(), counts).reshape(width, height)
    px_cap = np.repeat(cap_o.ravel(), counts).reshape(width, height)
    px_cap *= rays.inv_v
    use_side = px_t <= px_cap
    depth = np.ascontiguousarray(np.minimum(px_t, px_cap).T, dtype=np.float32)

    def choose(side_values, cap_values, none):
        side_run = np.where(side_seen, side_values[side_pick], none)
        cap_run = np.where(cap_seen, cap_values[cap_pick], none)
        px_side = np.repeat(side_run.ravel(), counts).reshape(width, height)
        px_cap_value = np.repeat(cap_run.ravel(), counts).reshape(width, height)
        return np.ascontiguousarray(np.where(use_side, px_side, px_cap_value).T)

    label = choose(obj_label, cap_label, np.int8(0))
    index = None
    if obj_cyl is not None:
        index = choose(obj_cyl, np.append(obj_cyl, np.int16(-1)), np.int16(-1))
    return depth, label, index


def _cone_block(cone: TargetCone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, rays: CameraRays, max_range):
    """Rows and columns of the image that can contain the cone, from its bounding cylinder (scalar maths)."""
    radius = float(cone.radius)
    base_x, base_y = cone.base_xy.tolist()
    rel_x, rel_y = base_x - cam_x, base_y - cam_y
    forward = rel_x * cos_yaw + rel_y * sin_yaw
    right = rel_x * sin_yaw - rel_y * cos_yaw
    if forward <= -radius:
        return 0, 0, 0, 0
    dist2 = rel_x * rel_x + rel_y * rel_y
    if forward <= radius * 1.000001:  # footprint straddles the image plane: take all columns
        col0, col1 = 0, rays.width
    else:
        # Columns whose ray (1, u) in the (forward, right) plane is tangent to the footprint circle solve
        # (right - u forward)^2 = R^2 (1 + u^2).
        a = forward * forward - radius * radius
        half = radius * math.sqrt(max(dist2 - radius * radius, 0.0))
        u_lo, u_hi = (right * forward - half) / a, (right * forward + half) / a
        col0, col1 = rays.columns.below_scalar(u_lo), rays.columns.upto_scalar(u_hi)
        if col1 <= col0:
            return 0, 0, 0, 0
    # z-depth of a footprint point = horizontal distance / sqrt(1 + u^2), within [dist - R, dist + R].
    u_max = max(abs(rays.u_list[col0]), abs(rays.u_list[col1 - 1]))
    dist = math.sqrt(dist2)
    t_min = max((dist - radius) / math.sqrt(1.0 + u_max * u_max), _TINY)
    if t_min > max_range:
        return 0, 0, 0, 0
    t_max = min(dist + radius, max_range)
    over = cam_z - float(cone.height)
    row0 = rays.rows.below_scalar(over / (t_max if over > 0 else t_min))
    row1 = rays.rows.upto_scalar(cam_z / t_min)
    return row0, row1, col0, col1


def _paint_cone(cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, rays, dirs, max_range, depth, label, index):
    """Ray-cone intersection in the cone's image block; writes the pixels where the cone is nearest.

    Surface: horizontal distance to the axis = k (H - z) with k = R / H and 0 <= z <= H. Along a ray
    (horizontal q0 + t d, height cam_z - v t) that is A t^2 + 2 B t + C = 0 with A = |d|^2 - k^2 v^2,
    B = q0 . d - k^2 w0 v, C = |q0|^2 - k^2 w0^2 (w0 = H - cam_z). A camera outside the (double) cone has C > 0;
    then the ray enters the double cone at t = C / (sqrt(B^2 - A C) - B) whatever the sign of A, and that is a
    hit iff the point lies on the real, lower part (0 <= z <= H). Otherwise (camera inside the upper nappe,
    i.e. above the apex and near the axis) both roots are tried.
    """
    row0, row1, col0, col1 = _cone_block(cone, cam_x, cam_y, cam_z, cos_yaw, sin_yaw, rays, max_range)
    if row1 <= row0 or col1 <= col0:
        return 0, 0
    cone_h, cone_r = float(cone.height), float(cone.radius)
    k2 = (cone_r / cone_h) ** 2
    q0x, q0y = cam_x - float(cone.base_xy[0]), cam_y - float(cone.base_xy[1])
    w0 = cone_h - cam_z
    k2v2, k2w0v, t_min, t_max = (x[row0:row1] for x in rays.cone_rows(cam_z, cone_r, cone_h, max_range))
    a = rays.dd[col0:col1] - k2v2
    b = np.array((q0x, q0y)) @ dirs[:, col0:col1] - k2w0v
    c = q0x * q0x + q0y * q0y - k2 * w0 * w0
    disc = b * b
    disc -= a * c
    # On the real cone 0 <= z = cam_z - v t <= H, and within range: per row, t in [t_min, t_max].
    if c > 0.0:
        # No real root (disc < 0) gives NaN, an entry behind the camera (den <= 0) a negative or infinite t:
        # each fails the t range test, so no mask is needed for them.
        with np.errstate(invalid="ignore", divide="ignore"):
            den = np.sqrt(disc, out=disc)
            den -= b
            t = np.divide(c, den, out=den)
        ok = t >= t_min
        ok &= t <= t_max
    else:
        real = disc >= 0.0
        sq = np.sqrt(np.maximum(disc, 0.0, out=disc), out=disc)
        q = -(b + np.copysign(sq, b))
        q[q == 0.0] = _TINY
        a[a == 0.0] = _TINY
        roots = np.stack((q / a, c / q))
        roots[(roots <= 0.0) | ~real] = _INF
        z = cam_z - rays.v[row0:row1, None] * np.minimum(roots, 1e300)
        roots[(z < 0.0) | (z > cone_h)] = _INF
        t = roots.min(axis=0)
        ok = (t < _INF) & (t >= t_min)
        ok &= t <= t_max
    block = depth[row0:row1, col0:col1]
    nearest = ok & (t < block)
    np.copyto(block, t, where=nearest, casting="same_kind")
    np.copyto(label[row0:row1, col0:col1], cone.label, where=nearest, casting="unsafe")
    if index is not None:
        np.copyto(index[row0:row1, col0:col1], -1, where=nearest, casting="unsafe")
    return int(np.count_nonzero(nearest)), int(np.count_nonzero(ok))


# --- Reference: the same scene in MuJoCo, rendered by mj_multiRay -------------------------------------------


def prism_scene_mjcf(scene: PrismScene, cone_facets: int = 64) -> tuple[str, np.ndarray]:
    """MJCF of the scene (the cone as a mesh with cone_facets side facets) and the label of each geom id."""
    geoms, labels = [], []
    if scene.floor_label is not None:
        geoms.append('<geom type="plane" size="0 0 1"/>')
        labels.append(scene.floor_label)
    for (x, y), r, h, lab in zip(
        scene.cyl_xy, scene.cyl_radius, scene.cyl_height, scene.cyl_label, strict=True
    ):
        geoms.append(
            f'<geom type="cylinder" size="{_num(r)} {_num(h / 2)}" pos="{_num(x)} {_num(y)} {_num(h / 2)}"/>'
        )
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
        geoms.append(
            f'<geom type="mesh" mesh="target_cone" pos="{_num(cone.base_xy[0])} {_num(cone.base_xy[1])} 0"/>'
        )
        labels.append(cone.label)
    xml = f"<mujoco>{asset}<worldbody>{''.join(geoms)}</worldbody></mujoco>"
    return xml, np.asarray(labels, np.int8)


def _num(x) -> str:
    return f"{float(x):.17g}"


def camera_ray_directions(cam_yaw: float, rays: CameraRays) -> np.ndarray:
    """(H*W, 3) world directions of the unnormalised pixel rays, row-major, as mj_multiRay wants them."""
    cos_yaw, sin_yaw = math.cos(cam_yaw), math.sin(cam_yaw)
    vec = np.empty((rays.height, rays.width, 3))
    vec[..., 0] = cos_yaw + sin_yaw * rays.u
    vec[..., 1] = sin_yaw - cos_yaw * rays.u
    vec[..., 2] = -rays.v[:, None]
    return vec.reshape(-1, 3)


class MujocoReference:
    """The same scene compiled to MuJoCo and rendered with one mj_multiRay call per frame: the ground truth
    the analytic renderer is tested and timed against."""

    def __init__(self, scene: PrismScene, cone_facets: int = 64) -> None:
        import mujoco

        self._mujoco = mujoco
        xml, self.geom_label = prism_scene_mjcf(scene, cone_facets)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.scene = scene
        self._n_cyl = len(scene.cyl_xy)
        self._first_cyl = 0 if scene.floor_label is None else 1
        mujoco.mj_forward(self.model, self.data)

    def sync(self) -> None:
        """Copy the scene's current cylinder positions into the model (obstacles move every step)."""
        ids = slice(self._first_cyl, self._first_cyl + self._n_cyl)
        self.model.geom_pos[ids, :2] = self.scene.cyl_xy
        self._mujoco.mj_forward(self.model, self.data)

    def cast(self, cam_xyz, vec: np.ndarray, geom_id: np.ndarray, dist: np.ndarray, max_range: float) -> None:
        """The bare mj_multiRay call: first geom id (-1: none) and ray parameter for each direction."""
        self._mujoco.mj_multiRay(
            self.model, self.data, np.asarray(cam_xyz, np.float64), vec.ravel(), None, 1, -1, geom_id, dist,
            None, len(vec), max_range * 10.0,
        )  # fmt: skip

    def render(self, cam_xyz, cam_yaw: float, rays: CameraRays, max_range: float):
        """Depth (H, W) float64 (inf = nothing within max_range) and labels, as render_depth reports them."""
        vec = camera_ray_directions(cam_yaw, rays)
        geom_id = np.empty(len(vec), np.int32)
        dist = np.empty(len(vec))
        self.cast(cam_xyz, vec, geom_id, dist, max_range)
        miss = (geom_id < 0) | (dist > max_range)
        shape = (rays.height, rays.width)
        depth = np.where(miss, np.inf, dist).reshape(shape)
        label = np.where(miss, 0, self.geom_label[np.maximum(geom_id, 0)]).astype(np.int8).reshape(shape)
        return depth, label


# --- Standard scenes and the benchmark --------------------------------------------------------------------

TRAIN_RAYS = dict(width=80, height=48, fx=57.8, fy=57.8, cx=40.0, cy=24.0)
"""Training depth camera: 48 x 80, colour HFOV 69.4 deg."""
LIVE_RAYS = dict(width=848, height=480, fx=612.8, fy=612.8, cx=424.0, cy=240.0)
"""The live stack's 848 x 480 at the same field of view."""


def arena_walls(size_x: float, size_y: float, height: float, thickness: float = 0.1):
    """Four thin walls centred on the border of a size_x x size_y arena centred on the origin: (min, max)."""
    hx, hy, ht = size_x / 2, size_y / 2, thickness / 2
    box_min = [(hx - ht, -hy), (-hx - ht, -hy), (-hx, hy - ht), (-hx, -hy - ht)]
    box_max = [(hx + ht, hy), (-hx + ht, hy), (hx, hy + ht), (hx, -hy + ht)]
    return np.array(box_min), np.array(box_max)


LABEL_FLOOR, LABEL_WALL, LABEL_OBSTACLE, LABEL_TARGET = 1, 2, 3, 4


def standard_scene(name: str, rng: np.random.Generator) -> PrismScene:
    """'dynamic12': 5 x 5 m arena, 12 cylinders r 0.05 h 0.24; 'room': 9.5 x 7 m, 5 pedestrians r 0.2 h 1.7.
    Both with walls (0.1 m thick), floor and the target cone (r 0.1, h 0.3), placed at random."""
    if name == "dynamic12":
        size, n, radius, height, wall_h = (5.0, 5.0), 12, 0.05, 0.24, 0.5
    elif name == "room":
        size, n, radius, height, wall_h = (9.5, 7.0), 5, 0.2, 1.7, 2.5
    else:
        raise ValueError(f"unknown scene {name!r}")
    half = np.array(size) / 2 - 0.3
    box_min, box_max = arena_walls(*size, wall_h)
    return PrismScene(
        cyl_xy=rng.uniform(-half, half, (n, 2)),
        cyl_radius=np.full(n, radius),
        cyl_height=np.full(n, height),
        cyl_label=np.full(n, LABEL_OBSTACLE),
        box_min=box_min,
        box_max=box_max,
        box_height=np.full(4, wall_h),
        box_label=np.full(4, LABEL_WALL),
        cone=TargetCone(rng.uniform(-half, half), 0.1, 0.3, LABEL_TARGET),
        floor_label=LABEL_FLOOR,
    )


def random_camera_poses(scene: PrismScene, rng: np.random.Generator, count: int, clearance: float = 0.15):
    """Camera poses (xyz, yaw) at CAMERA_HEIGHT_M inside the walls, clear of the cylinders."""
    # Inside the walls as standard_scene orders them: east, west, north, south.
    lo = np.array((scene.box_max[1][0], scene.box_max[3][1])) + clearance
    hi = np.array((scene.box_min[0][0], scene.box_min[2][1])) - clearance
    poses = []
    while len(poses) < count:
        xy = rng.uniform(lo, hi)
        if len(scene.cyl_xy) and np.min(np.hypot(*(scene.cyl_xy - xy).T) - scene.cyl_radius) < clearance:
            continue
        poses.append((np.array((xy[0], xy[1], CAMERA_HEIGHT_M)), float(rng.uniform(-math.pi, math.pi))))
    return poses


def facing_target_poses(scene: PrismScene, poses, rng: np.random.Generator, spread: float = 0.35):
    """The same camera positions turned towards the target (+- spread rad): the usual view in training."""
    base = scene.cone.base_xy
    return [
        (cam, math.atan2(base[1] - cam[1], base[0] - cam[0]) + rng.uniform(-spread, spread))
        for cam, _ in poses
    ]


def _bench_case(scene, reference, rays, poses, frames: int, reference_every: int) -> dict:
    """Median wall time per frame of render_depth and of the bare mj_multiRay call, interleaved (one
    mj_multiRay per reference_every frames) so that load on the machine weighs on both alike."""
    geom_id = np.empty(rays.width * rays.height, np.int32)
    dist = np.empty(rays.width * rays.height)
    directions = [camera_ray_directions(yaw, rays) for _, yaw in poses[:: max(1, len(poses) // 10)]]
    ours, theirs = [], []
    for i in range(frames):
        cam, yaw = poses[i % len(poses)]
        start = time.perf_counter()
        render_depth(scene, cam, yaw, rays, 8.0)
        ours.append(time.perf_counter() - start)
        if i % reference_every == 0:
            vec = directions[(i // reference_every) % len(directions)]
            start = time.perf_counter()
            reference.cast(cam, vec, geom_id, dist, 8.0)
            theirs.append(time.perf_counter() - start)
    ours_ms, theirs_ms = statistics.median(ours) * 1e3, statistics.median(theirs) * 1e3
    return {"prism_ms": ours_ms, "multiray_ms": theirs_ms, "speedup": theirs_ms / ours_ms}


def bench_prism_depth(frames: int = 1000, seed: int = 0) -> dict:
    """Median ms per frame of render_depth and of mj_multiRay on the same scenes, rays and camera positions.

    Cases: dynamic12 and room at the training 48 x 80 (random headings, and for dynamic12 also facing the
    target, the usual view in training, where the cone's per-pixel solve adds to the cost) and at the live
    848 x 480 (a twentieth of the frames). One core, numpy only; the pose changes every frame. The mj_multiRay
    time is the bare call (ray directions prepared outside the timer), which flatters it.
    """
    rng = np.random.default_rng(seed)
    train, live = CameraRays.pinhole(**TRAIN_RAYS), CameraRays.pinhole(**LIVE_RAYS)
    results = {}
    for scene_name in ("dynamic12", "room"):
        scene = standard_scene(scene_name, rng)
        poses = random_camera_poses(scene, rng, 50)
        reference = MujocoReference(scene)
        results[f"{scene_name}_48x80"] = _bench_case(scene, reference, train, poses, frames, 5)
        if scene_name == "dynamic12":
            facing = facing_target_poses(scene, poses, rng)
            results[f"{scene_name}_48x80_facing_target"] = _bench_case(
                scene, reference, train, facing, frames, 5
            )
        results[f"{scene_name}_848x480"] = _bench_case(
            scene, reference, live, poses, max(frames // 20, 10), 4
        )
    return results
