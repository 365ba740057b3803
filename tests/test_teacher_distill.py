"""The privileged teacher (a training aid) and DAgger distillation into the deployed network."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from policy.checkpoint import load_agent
from policy.distill import DistillConfig, Distiller, cosine_factor
from policy.teacher import PrivilegedTeacher, TeacherConfig
from robot.platform import CONTROL_PERIOD_S

FAR_WALL = np.array([[20.0, 20.0, 21.0, 21.0, 1.0]])
RADIUS = 0.25


def state(obstacle_xy, obstacle_vel, yaw: float = 0.0) -> dict[str, np.ndarray]:
    return {
        "robot_pose": np.array([0.0, 0.0, yaw]),
        "robot_twist": np.zeros(2),
        "target_xy": np.array([3.0, 0.0]),
        "obstacle_xy": np.asarray(obstacle_xy, float).reshape(-1, 2),
        "obstacle_vel": np.asarray(obstacle_vel, float).reshape(-1, 2),
    }


def test_teacher_drives_at_a_clear_target_and_dodges_a_crossing_pedestrian() -> None:
    teacher = PrivilegedTeacher(RADIUS, FAR_WALL)
    clear = teacher.act(state([], []))
    assert clear[0] > 0.3 and abs(clear[1]) < 0.2
    # Beside the robot, out of the camera's view, walking into its path.
    crossing = state([[0.3, 0.7]], [[0.0, -0.6]])
    dodged = teacher.act(crossing)
    assert not np.allclose(dodged, clear)


def test_fov_aware_teacher_ignores_what_the_camera_never_saw() -> None:
    crossing = state([[0.3, 0.7]], [[0.0, -0.6]])
    clear = PrivilegedTeacher(RADIUS, FAR_WALL).act(state([], []))
    fov = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4))
    assert not fov.visible_obstacles(crossing)[0]
    fov.reset()
    np.testing.assert_allclose(fov.act(crossing), clear)


def test_an_occlusion_aware_teacher_sees_only_what_is_in_the_cameras_line_of_sight() -> None:
    # Three cylinders ahead: a near one, one straight behind it, one behind it but half a metre aside.
    scene = state([[1.0, 0.0], [2.0, 0.0], [2.5, 0.5]], np.zeros((3, 2)))
    knowing = PrivilegedTeacher(0.05, FAR_WALL, TeacherConfig(fov_deg=69.4))
    seeing = PrivilegedTeacher(0.05, FAR_WALL, TeacherConfig(fov_deg=69.4, occlusion=True))
    assert knowing.visible_obstacles(scene).tolist() == [True, True, True]
    assert seeing.visible_obstacles(scene).tolist() == [True, False, True]
    # Edged aside by less than its own radius it shows a sliver past the near one's edge, and is seen.
    edged = state([[1.0, 0.0], [2.0, 0.09]], np.zeros((2, 2)))
    seeing.reset()
    assert seeing.visible_obstacles(edged).tolist() == [True, True]
    # Walker-sized discs: a far one off the near one's centre line, but inside its wider shadow, stays hidden.
    wide = PrivilegedTeacher(0.3, FAR_WALL, TeacherConfig(fov_deg=69.4, occlusion=True))
    assert wide.visible_obstacles(state([[1.0, 0.0], [3.0, 0.2]], np.zeros((2, 2)))).tolist() == [True, False]


def test_fov_aware_teacher_remembers_a_seen_obstacle_for_memory_s() -> None:
    config = TeacherConfig(fov_deg=69.4, memory_s=0.5)
    teacher = PrivilegedTeacher(RADIUS, FAR_WALL, config)
    ahead = state([[2.0, 0.0]], [[0.0, 0.0]])
    behind = state([[-2.0, 0.0]], [[0.0, 0.0]])
    assert teacher.visible_obstacles(ahead)[0]
    remembered = [bool(teacher.visible_obstacles(behind)[0]) for _ in range(8)]
    steps = round(config.memory_s / CONTROL_PERIOD_S)
    assert remembered[:steps] == [True] * steps and not any(remembered[steps:])
    teacher.reset()
    assert not teacher.visible_obstacles(behind)[0], "reset forgets"


@pytest.mark.parametrize("fov_aware", [False, True])
def test_distill_round_writes_a_policy_that_init_from_resumes(tmp_path, fov_aware: bool) -> None:
    # The FOV-aware case also grows the student a depth memory on resuming, as `--depth-memory` does.
    config = DistillConfig(scenarios=("static4",), rounds=1, steps_per_round=80, updates_per_round=3,
                           batch_size=16, capacity=1000, eval_episodes=1, eval_scenario="static4",
                           num_threads=1, fov_aware_teacher=fov_aware)
    summary = Distiller(config, tmp_path / "a").run()
    assert summary["dataset"] >= 80
    for name in ("policy.pt", "best_policy.pt", "distill_log.csv", "summary.json"):
        assert (tmp_path / "a" / name).is_file()
    algo, first = load_agent(tmp_path / "a" / "policy.pt")
    assert algo == "san-td3"
    resumed = Distiller(dataclasses.replace(config, init_from=str(tmp_path / "a" / "policy.pt"),
                                            depth_memory=fov_aware), tmp_path / "b")
    for a, b in zip(first.actor.parameters(), resumed.agent.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert resumed.agent.encoder.san.config.depth_bins == (16 if fov_aware else 0)
    assert ("depth_history" in resumed.data.arrays) == fov_aware, "profiles are stored only for a depth memory"
    if fov_aware:
        fast = resumed.optimizer.param_groups[1]
        assert fast["params"] == [resumed.agent.encoder.san.embed_profile.weight]
        assert fast["lr"] == pytest.approx(config.lr * config.profile_lr_scale)
        resumed.collect(40, beta=0.0)
        obs = resumed.data.sample(np.random.default_rng(0), 8).obs
        assert obs["depth_history"].shape == (8, 20, 16) and 0.0 < obs["depth_history"].max() <= 1.0
        assert resumed.train(2) > 0.0


def _one_round_ego_student(run_dir, scenario: str, **ego_shape) -> tuple[DistillConfig, object]:
    """A one-round distillation of a student with an egocentric memory of `ego_shape`, and its student."""
    config = DistillConfig(scenarios=(scenario,), rounds=1, steps_per_round=60, updates_per_round=2,
                           batch_size=16, capacity=1000, eval_episodes=1, eval_scenario=scenario,
                           num_threads=1, ego_sectors=36, depth_memory=True, **ego_shape)
    Distiller(config, run_dir).run()
    return config, load_agent(run_dir / "policy.pt")[1]


def test_a_student_with_a_longer_recency_map_trains_and_its_continuation_keeps_the_map(tmp_path) -> None:
    config, student = _one_round_ego_student(tmp_path / "a", "static4", ego_steps=20, ego_recency=True)
    san = student.encoder.san.config
    assert (san.ego_steps, san.ego_recency, san.ego_mirrored) == (20, True, False)
    assert student.encoder.san.ego_embed[0].in_features == 72, "nearness and recency, 36 directions each"
    again = dataclasses.replace(config, init_from=str(tmp_path / "a" / "policy.pt"))
    assert Distiller(again, tmp_path / "b").agent.encoder.san.config == san
    with pytest.raises(ValueError, match="ego_recency: the student of .* has True, asked for False"):
        Distiller(dataclasses.replace(again, ego_recency=False), tmp_path / "c")


def test_a_student_with_a_carved_map_trains_and_its_continuation_keeps_the_carving(tmp_path) -> None:
    config, student = _one_round_ego_student(tmp_path / "a", "dynamic4", ego_steps=10, ego_carve=True)
    assert (student.encoder.san.config.ego_steps, student.encoder.san.config.ego_carve) == (10, True)
    again = dataclasses.replace(config, init_from=str(tmp_path / "a" / "policy.pt"), ego_carve=False)
    with pytest.raises(ValueError, match="ego_carve: the student of .* has True, asked for False"):
        Distiller(again, tmp_path / "b")


def test_fov_aware_teacher_can_keep_full_information_where_obstacles_cross() -> None:
    from policy.distill import teacher_for
    from sim.env import CrowdNavEnv

    crossing, brownian, room = (CrowdNavEnv(scenario=name) for name in ("crossing8", "dynamic8", "room_crossing"))
    limited = teacher_for(crossing, True).config
    assert limited.fov_deg is not None and not limited.use_velocity, "the shipped recipe: static assumption"
    assert teacher_for(crossing, True, full_for_crossing=True).config.fov_deg is None
    assert teacher_for(room, True, full_for_crossing=True).config.fov_deg is None
    assert teacher_for(room, True).config.use_velocity, "fast walkers keep their velocity"
    assert teacher_for(brownian, True, full_for_crossing=True).config.fov_deg is not None


def test_the_rooms_can_have_a_teacher_gap_of_their_own(tmp_path) -> None:
    """`--teacher-gap-large`: the gap in the rooms only; the small arenas keep `--teacher-gap`, and without
    it the rooms do too. A Distiller hands it to the teachers of its rooms, and refuses a gap <= 0."""
    from policy.distill import teacher_for
    from sim.env import CrowdNavEnv

    small, room = CrowdNavEnv(scenario="dynamic8"), CrowdNavEnv(scenario="room_static")
    assert teacher_for(small, True, safety_gap_m=0.25, large_arena_gap_m=0.2).config.safety_gap_m == 0.25
    assert teacher_for(room, True, safety_gap_m=0.25, large_arena_gap_m=0.2).config.safety_gap_m == 0.2
    assert teacher_for(room, True, safety_gap_m=0.25).config.safety_gap_m == 0.25
    config = DistillConfig(scenarios=("dynamic8", "room_static"), rounds=1, steps_per_round=10,
                           updates_per_round=1, capacity=500, eval_episodes=1, num_threads=1,
                           fov_aware_teacher=True, teacher_gap_m=0.25, teacher_gap_large_m=0.2)
    gaps = {name: t.config.safety_gap_m for name, t in Distiller(config, tmp_path).teachers.items()}
    assert gaps == {"dynamic8": 0.25, "room_static": 0.2}
    with pytest.raises(ValueError, match="teacher_gap_large_m must be > 0"):
        DistillConfig(teacher_gap_large_m=0.0)


def collected(run_dir, scenario: str, steps: int, beta: float, **settings) -> Distiller:
    """A one-round distiller on `scenario` that has collected `steps` steps (teacher share `beta`)."""
    config = DistillConfig(scenarios=(scenario,), rounds=1, steps_per_round=steps, updates_per_round=1,
                           capacity=steps + 400, eval_episodes=1, num_threads=1, **settings)
    distiller = Distiller(config, run_dir)
    distiller.collect(steps, beta=beta)
    return distiller


def test_samples_beside_an_obstacle_weigh_more_and_weight_one_is_plain_mse(tmp_path) -> None:
    import torch.nn.functional as F

    from policy.networks import obs_to_tensors

    distiller = collected(tmp_path, "dynamic12", 150, beta=1.0, batch_size=32, near_weight=3.0)
    weights = distiller.data.arrays["weight"][: distiller.data.size]
    assert set(np.unique(weights)) <= {1.0, 3.0} and (weights == 3.0).any() and (weights == 1.0).any()
    np.testing.assert_array_equal(weights == 3.0, distiller.data.arrays["near"][: distiller.data.size])
    # With every weight 1 the weighted loss is the mean squared error.
    distiller.data.arrays["weight"][:] = 1.0
    state = distiller.rng.bit_generator.state
    batch = distiller.data.sample(distiller.rng, 32)
    with torch.no_grad():
        predicted = distiller.agent.actor(distiller.agent.encoder(obs_to_tensors(batch.obs)))
        target = distiller.scaler.to_normalised(torch.as_tensor(batch.label))
        expected = F.mse_loss(predicted, target).item()
        per_sample = ((predicted - target) ** 2).mean(dim=-1).numpy()
    assert batch.near.any() and not batch.near.all()
    distiller.rng.bit_generator.state = state
    distiller.optimizer.param_groups[0]["lr"] = 0.0  # measure the loss, leave the student as it is
    assert distiller.train(1) == pytest.approx(expected, rel=1e-5)
    # The log's split: the squared error of the samples beside an obstacle, and of the rest.
    assert distiller.loss_split["near"] == pytest.approx(per_sample[batch.near].mean(), rel=1e-5)
    assert distiller.loss_split["far"] == pytest.approx(per_sample[~batch.near].mean(), rel=1e-5)


def test_a_cosine_round_anneals_every_rate_to_the_floor_and_restores_it(tmp_path) -> None:
    assert cosine_factor(0, 5, 0.05) == 1.0 and cosine_factor(4, 5, 0.05) == pytest.approx(0.05)
    assert cosine_factor(2, 5, 0.05) == pytest.approx(0.525)
    distiller = collected(tmp_path, "static4", 60, beta=1.0, batch_size=8, lr_schedule="cosine")
    assert len(distiller.optimizer.param_groups) == 1
    distiller.optimizer.add_param_group({"params": [torch.nn.Parameter(torch.zeros(1))], "lr": 1e-2})
    seen: list[list[float]] = []
    step = distiller.optimizer.step

    def recording_step(*args, **kwargs):
        seen.append([group["lr"] for group in distiller.optimizer.param_groups])
        return step(*args, **kwargs)

    distiller.optimizer.step = recording_step
    distiller.train(5)
    lrs = np.array(seen)
    assert lrs[0] == pytest.approx([3e-4, 1e-2]) and lrs[-1] == pytest.approx([3e-4 * 0.05, 1e-2 * 0.05])
    assert (np.diff(lrs, axis=0) < 0).all(), "each rate falls through the round"
    assert [g["lr"] for g in distiller.optimizer.param_groups] == pytest.approx([3e-4, 1e-2])


def test_constant_schedule_keeps_the_rate_and_a_bad_schedule_is_refused(tmp_path) -> None:
    distiller = collected(tmp_path, "static4", 40, beta=1.0, batch_size=8)
    seen: list[float] = []
    step = distiller.optimizer.step
    distiller.optimizer.step = lambda: (seen.append(distiller.optimizer.param_groups[0]["lr"]), step())
    distiller.train(3)
    assert seen == [3e-4] * 3
    with pytest.raises(ValueError, match="lr_schedule"):
        DistillConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="lr_floor"):
        DistillConfig(lr_floor=1.5)


def test_distill_refuses_a_weight_that_is_not_positive(tmp_path) -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "robot.cli", "distill", "--near-weight", "0", "--run-dir",
                           str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "near_weight" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()


def test_teacher_gap_and_memory_replace_the_planner_defaults_in_distill_and_eval() -> None:
    from policy.distill import teacher_for
    from policy.evaluation import make_controller, parse_teacher_spec
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="dynamic8")
    default = teacher_for(env, True).config
    tuned = teacher_for(env, True, safety_gap_m=0.2, memory_s=2.0).config
    assert (tuned.safety_gap_m, tuned.memory_s) == (0.2, 2.0)
    assert dataclasses.replace(tuned, safety_gap_m=default.safety_gap_m, memory_s=default.memory_s) == default
    controller = make_controller("teacher-fov:gap=0.2,memory=2.0,crossing=full")
    controller.bind(env)
    assert controller.teacher.config == teacher_for(env, True, True, 0.2, 2.0).config
    plain = {"fov_aware": False, "full_for_crossing": False, "safety_gap_m": None, "memory_s": None,
             "search": False, "search_spin_s": None, "belief_spread_mps": None, "occlusion": False,
             "belief_coast_s": 0.0, "look_weight": 0.0, "acceleration_limited": False, "velocity_decay_s": None}
    assert make_controller("teacher").settings == plain
    assert make_controller("teacher-fov:search").settings == {**plain, "fov_aware": True, "search": True}
    assert make_controller("teacher-fov:search=auto,spin=3").settings == {
        **plain, "fov_aware": True, "search": "auto", "search_spin_s": 3.0}
    assert make_controller("teacher-fov:belief=0.2").settings == {**plain, "fov_aware": True, "belief_spread_mps": 0.2}
    assert make_controller("teacher-fov:occlusion=1").settings == {**plain, "fov_aware": True, "occlusion": True}
    assert teacher_for(env, True, occlusion=True).config.occlusion
    assert make_controller("teacher:accel=1").settings == {**plain, "acceleration_limited": True}
    assert teacher_for(env, acceleration_limited=True).config.acceleration_limited
    assert teacher_for(env, True, belief_spread_mps=0.2).config.belief_spread_mps == 0.2
    assert make_controller("teacher-fov:decay=0.5").settings == {**plain, "fov_aware": True, "velocity_decay_s": 0.5}
    fading = teacher_for(env, True, velocity_decay_s=0.5).config  # the limited teacher plans velocities again
    assert (fading.use_velocity, fading.velocity_decay_s, default.use_velocity) == (True, 0.5, False)
    for bad in ("teacher-fov:gap=0", "teacher-fov:memory=x", "teacher:speed=1", "teacher-fov:search=wander",
                "teacher-fov:belief=-1", "teacher-fov:occlusion=2", "teacher:accel=2", "teacher:decay=0"):
        with pytest.raises(ValueError, match="teacher option"):
            parse_teacher_spec(bad)
    with pytest.raises(ValueError, match="teacher_gap_m"):
        DistillConfig(teacher_gap_m=-0.1)
    with pytest.raises(ValueError, match="teacher_belief_mps"):
        DistillConfig(teacher_belief_mps=0.0)


def test_a_belief_teacher_plans_an_obstacle_out_of_view_where_it_was_last_seen() -> None:
    spread = 0.2
    believing = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4, belief_spread_mps=spread))
    knowing = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4))
    seen = state([[1.0, 0.0]], [[0.0, 0.5]])  # in the path, in view
    gone = state([[1.0, 2.0]], [[0.0, 0.5]])  # it walked out of view to the left
    usable = believing.visible_obstacles(seen)
    xy, vel, berth = believing.believed_obstacles(seen, usable)
    np.testing.assert_allclose(xy, [[1.0, 0.0]])
    np.testing.assert_allclose(vel, [[0.0, 0.5]])
    np.testing.assert_allclose(berth, [0.0])
    knowing.act(seen)
    for tick in range(1, 6):
        usable = believing.visible_obstacles(gone)
        xy, vel, berth = believing.believed_obstacles(gone, usable)
        np.testing.assert_allclose(xy, [[1.0, 0.0]], err_msg="where it was last seen, not where it is")
        np.testing.assert_allclose(vel, [[0.0, 0.0]])
        np.testing.assert_allclose(berth, [spread * tick * CONTROL_PERIOD_S])
    # The teacher that knows where it went drives straight at the target; the believing one steers round
    # the place it last saw it.
    believing.act(gone)
    clear = PrivilegedTeacher(RADIUS, FAR_WALL).act(state([], []))
    np.testing.assert_allclose(knowing.act(gone), clear)
    assert not np.allclose(believing.act(gone), clear)


def test_a_coasting_belief_carries_an_obstacle_out_of_view_on_by_its_last_seen_velocity_then_stops_it() -> None:
    coast_s = 0.3
    coasting = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4, belief_spread_mps=0.2,
                                                                 belief_coast_s=coast_s))
    coasting.visible_obstacles(state([[1.0, 0.0]], [[0.0, 0.5]]))  # seen walking left at 0.5 m/s
    gone = state([[1.0, 2.0]], [[0.0, -0.3]])  # out of view, now walking back: the teacher cannot know that
    for tick in range(1, 7):
        usable = coasting.visible_obstacles(gone)
        xy, vel, _berth = coasting.believed_obstacles(gone, usable)
        np.testing.assert_allclose(xy, [[1.0, 0.5 * min(tick * CONTROL_PERIOD_S, coast_s)]], atol=1e-9)
        np.testing.assert_allclose(vel, [[0.0, 0.0]])
    from policy.evaluation import make_controller

    assert make_controller("teacher-fov:belief=0.2,coast=0.5").settings["belief_coast_s"] == 0.5


def test_a_fading_velocity_carries_an_obstacle_at_most_tau_seconds_of_its_speed_so_it_walls_off_less() -> None:
    tau = 0.3
    kept = PrivilegedTeacher(0.05, FAR_WALL)
    fading = PrivilegedTeacher(0.05, FAR_WALL, TeacherConfig(velocity_decay_s=tau))
    np.testing.assert_allclose(fading._carried_s(), tau * (1 - np.exp(-fading.times / tau)))
    assert fading._carried_s()[-1] < tau < kept._carried_s()[-1] == pytest.approx(TeacherConfig().horizon_s)
    # A cylinder 0.7 m left of the way ahead, walking towards it at 0.4 m/s: kept, it crosses the straight
    # full-speed rollout within the horizon; fading, it moves about 0.12 m and the way stays open.
    beside = state([[1.0, 0.7]], [[0.0, -0.4]])
    straight = int(np.flatnonzero((kept.candidates[:, 0] == kept.candidates[:, 0].max())
                                  & (np.abs(kept.candidates[:, 1]) < 1e-9))[0])
    gap_kept, gap_fading = kept.candidate_gaps(beside)[straight], fading.candidate_gaps(beside)[straight]
    assert gap_kept < 0.0 < TeacherConfig().safety_gap_m < gap_fading


def test_with_a_fading_velocity_a_belief_carries_an_obstacle_out_of_view_on_by_what_is_left_of_it() -> None:
    tau = 0.5
    fading = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4, belief_spread_mps=0.2,
                                                               belief_coast_s=0.3, velocity_decay_s=tau))
    fading.visible_obstacles(state([[1.0, 0.0]], [[0.0, 0.5]]))  # seen walking left at 0.5 m/s
    gone = state([[1.0, 2.0]], [[0.0, -0.3]])  # out of view: its true place and velocity stay unknown
    for tick in range(1, 12):
        usable = fading.visible_obstacles(gone)
        xy, vel, _berth = fading.believed_obstacles(gone, usable)
        age = tick * CONTROL_PERIOD_S  # the coast cap (0.3 s) does not apply: the fade ends the coasting
        np.testing.assert_allclose(xy, [[1.0, 0.5 * tau * (1 - np.exp(-age / tau))]], atol=1e-9)
        np.testing.assert_allclose(vel, [[0.0, 0.5 * np.exp(-age / tau)]], atol=1e-9)


def test_a_looking_teacher_glances_where_it_has_not_looked_lately_and_forgets_what_it_just_saw() -> None:
    from policy.evaluation import make_controller

    # An empty arena, the target straight ahead: after a second of looking ahead, everything but the view
    # ahead is stale, so the looking teacher turns away from the straight line the plain one keeps.
    plain = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4))
    looking = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4, look_weight=3.0))
    for _ in range(10):
        straight, glance = plain.act(state([], [])), looking.act(state([], []))
    assert abs(straight[1]) < 1e-6 and abs(glance[1]) > 0.2
    ahead = looking._in_fov(np.array([0.0]))[0]
    assert ahead.any() and np.all(looking._stale_s[ahead] == 0.0)
    assert np.all(looking._stale_s[~ahead] == TeacherConfig().look_cap_s), "unseen directions stay unknown"
    looking.reset()
    assert np.all(looking._stale_s == TeacherConfig().look_cap_s)
    assert make_controller("teacher-fov:look=0.3").settings["look_weight"] == 0.3


def test_a_wider_gap_keeps_the_teacher_further_from_a_standing_obstacle() -> None:
    # An obstacle just beside the straight line to the target: the default gap passes it closer.
    scene = state([[1.2, 0.42]], [[0.0, 0.0]])
    closest = {}
    for gap in (0.12, 0.3):
        teacher = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(safety_gap_m=gap))
        pose, gaps = np.zeros(3), []
        for _ in range(40):
            v, w = teacher.act({**scene, "robot_pose": pose})
            pose = pose + CONTROL_PERIOD_S * np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])
            gaps.append(np.linalg.norm(pose[:2] - scene["obstacle_xy"][0]) - RADIUS - 0.105)
        closest[gap] = min(gaps)
    assert closest[0.3] > closest[0.12] and closest[0.3] >= 0.3 - 0.02


def test_an_acceleration_limited_rollout_brakes_from_the_present_speed_as_the_base_does() -> None:
    from sim.env import CrowdNavEnv

    limited = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(acceleration_limited=True))
    exact = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig())
    stop = int(np.flatnonzero((limited.candidates == (0.0, 0.0)).all(axis=1))[0])
    moving = np.array([0.55, 0.0, 0.0])
    # The arcs stop at once; the base at 1.5 m/s^2 needs 0.37 s and about 0.10 m.
    assert np.allclose(exact._rollout(np.zeros(3), moving)[stop], 0.0)
    braking = limited._rollout(np.zeros(3), moving)[stop]
    assert 0.09 < braking[-1, 0] < 0.11 and np.all(np.diff(braking[:, 0]) >= 0) and np.allclose(braking[:, 1], 0.0)
    # Already at a command, the rollout is its arc (to the integration's step).
    full_left = int(np.flatnonzero((limited.candidates == (0.55, 1.5)).all(axis=1))[0])
    np.testing.assert_allclose(limited._rollout(np.zeros(3), np.array([0.55, 0.0, 1.5]))[full_left],
                               exact._rollout(np.zeros(3))[full_left], atol=0.01)
    # And the sim's base brakes the same way: full speed, then the stop command.
    env = CrowdNavEnv(scenario="static4")
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.55, 0.0], np.float32))
    start = env.world.robot_pose.copy()
    path = limited._rollout(start, env.world.robot_twist)[stop]
    for t in range(4):
        env.step(np.array([0.0, 0.0], np.float32))
        np.testing.assert_allclose(env.world.robot_pose[:2], path[t], atol=0.01)


@pytest.mark.parametrize("argv, message", [
    (["distill", "--teacher-gap", "0"], "teacher_gap_m"),
    (["distill", "--teacher-belief", "0"], "teacher_belief_mps"),
    (["distill", "--teacher-velocity-decay", "0"], "teacher_velocity_decay_s"),
    (["distill", "--ego-memory", "--ego-steps", "21"], "ego_steps must be in 1..20"),
    (["distill", "--ego-recency"], "they need ego_sectors"),
    (["distill", "--ego-carve"], "they need ego_sectors"),
    (["eval", "--policy", "teacher-fov:gap=-1", "--episodes", "1"], "teacher option"),
])
def test_bad_teacher_settings_are_refused_with_a_message(tmp_path, argv, message) -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "robot.cli", *argv, *(["--run-dir", str(tmp_path / "run")]
                           if argv[0] == "distill" else [])], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_regret_is_zero_at_the_teachers_pick_and_largest_where_the_gap_breaks() -> None:
    from policy.teacher import REJECT_REGRET

    teacher = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(safety_gap_m=0.2))
    scene = state([[0.9, 0.0]], [[0.0, 0.0]])  # standing right in the way
    action, regret = teacher.act_with_regret(scene)
    np.testing.assert_array_equal(action, PrivilegedTeacher(RADIUS, FAR_WALL, teacher.config).act(scene))
    flat = regret.reshape(-1)
    pick = np.flatnonzero(np.all(teacher.candidates == action, axis=1))[0]
    assert regret.shape == (6, 13) and flat[pick] == 0.0 and flat.min() == 0.0
    straight_on = np.flatnonzero((teacher.candidates[:, 0] == teacher.candidates[:, 0].max())
                                 & (teacher.candidates[:, 1] == 0.0))[0]
    kept = flat < REJECT_REGRET
    assert not kept[straight_on] and kept.any(), "full speed at the cylinder breaks the gap; something keeps it"
    assert flat[~kept].min() > flat[kept].max() + REJECT_REGRET - 1e-9


def test_interpolated_regret_matches_the_grid_and_its_gradient_points_downhill() -> None:
    from policy.distill import interpolate_regret

    grid = torch.arange(6 * 13, dtype=torch.float32).reshape(1, 6, 13).repeat(3, 1, 1)
    v = torch.linspace(-1, 1, 6)
    w = torch.linspace(-1, 1, 13)
    corners = torch.tensor([[v[2], w[5]], [v[5], w[12]], [v[0], w[0]]])
    np.testing.assert_allclose(interpolate_regret(grid, corners).numpy(), [2 * 13 + 5, 5 * 13 + 12, 0.0], atol=1e-4)
    halfway = torch.tensor([[(v[1] + v[2]) / 2, w[3]]])
    assert interpolate_regret(grid[:1], halfway).item() == pytest.approx((13 + 3 + 26 + 3) / 2, abs=1e-4)
    action = torch.tensor([[0.1, 0.05]], requires_grad=True)
    interpolate_regret(grid[:1], action).sum().backward()
    assert (action.grad > 0).all(), "regret grows with v and w on this grid, so the gradient does too"


def test_distill_with_regret_weight_keeps_the_grids_and_adds_their_loss(tmp_path) -> None:
    distiller = collected(tmp_path, "dynamic8", 60, beta=0.0, batch_size=16, regret_weight=1.0)
    config = distiller.config
    grids = distiller.data.arrays["regret"][: distiller.data.size]
    assert grids.shape[1:] == (6, 13) and (grids.min(axis=(1, 2)) == 0).all() and grids.max() > 0
    state = distiller.rng.bit_generator.state
    distiller.optimizer.param_groups[0]["lr"] = 0.0
    with_regret = distiller.train(1)
    distiller.rng.bit_generator.state = state
    distiller.config = dataclasses.replace(config, regret_weight=0.0)
    assert with_regret > distiller.train(1), "the student's command has some regret"
    assert "regret" not in Distiller(dataclasses.replace(config, regret_weight=0.0), tmp_path / "b").data.arrays


def test_a_searching_teacher_turns_left_until_the_target_is_found() -> None:
    config = TeacherConfig(fov_deg=69.4, search_until_found=True)
    scene = {**state([], []), "target_xy": np.array([0.0, -3.0])}  # to the right, out of view
    searching = PrivilegedTeacher(RADIUS, FAR_WALL, config).act({**scene, "target_found": np.array(False)})
    assert searching[1] > 1.0 and searching[0] < 0.2, "on the spot, to the left, whichever way the target is"
    found = PrivilegedTeacher(RADIUS, FAR_WALL, config).act({**scene, "target_found": np.array(True)})
    assert found[1] < 0.0, "found: the short way round"
    # Still keeps clear while it searches: a cylinder closing on the spot it turns on makes it move.
    closing = {**state([[0.55, 0.0]], [[-0.4, 0.0]]), "target_xy": np.array([0.0, -3.0]), "target_found": np.array(False)}
    dodge = PrivilegedTeacher(RADIUS, FAR_WALL, TeacherConfig(fov_deg=69.4, search_until_found=True, use_velocity=True))
    assert not np.allclose(dodge.act(closing), searching)


def test_the_env_says_when_the_robots_detector_has_found_the_target() -> None:
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="dynamic8")
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        if not obs["target"][0]:
            break
    assert not env.privileged_state()["target_found"]
    for _ in range(60):  # turning on the spot finds it
        obs, *_ = env.step(np.array([0.0, 1.25], np.float32))
        if obs["target"][0]:
            break
    assert obs["target"][0] and env.privileged_state()["target_found"]


def test_a_moving_search_spins_a_full_turn_then_drives_to_the_memorys_waypoint() -> None:
    config = TeacherConfig(fov_deg=69.4, search_until_found=True, search_mode="spin_then_waypoint")
    scene = {**state([], []), "target_xy": np.array([0.0, -3.0]), "target_found": np.array(False),
             "search_waypoint_xy": np.array([0.0, 3.0])}  # waypoint to the left, target (unknown) to the right
    spinning = PrivilegedTeacher(RADIUS, FAR_WALL, config).act({**scene, "search_s": np.array(1.0)})
    assert spinning[1] > 1.0 and spinning[0] < 0.2, "first a turn on the spot"
    full_turn_s = 2 * np.pi / config.search_w_radps
    driving = PrivilegedTeacher(RADIUS, FAR_WALL, config).act({**scene, "search_s": np.array(full_turn_s + 0.1)})
    assert driving[1] > 0.5, "then towards the waypoint, not the target it cannot know"
    ahead = PrivilegedTeacher(RADIUS, FAR_WALL, dataclasses.replace(config, search_mode="waypoint"))
    straight = ahead.act({**scene, "search_s": np.array(0.0), "search_waypoint_xy": np.array([7.0, 0.0])})
    assert straight[0] > 0.4 and abs(straight[1]) < 0.3, "waypoint mode drives at once"
    there = ahead.act({**scene, "search_s": np.array(0.0), "search_waypoint_xy": np.array([0.3, 0.0])})
    assert there[1] > 1.0 and there[0] < 0.2, "at the waypoint it turns on the spot"
    with pytest.raises(ValueError, match="search_mode"):
        PrivilegedTeacher(RADIUS, FAR_WALL, dataclasses.replace(config, search_mode="wander")).act(scene)


def test_auto_search_drives_on_in_rooms_and_finds_a_target_that_spinning_never_sees() -> None:
    from policy.distill import teacher_for
    from policy.evaluation import make_controller, run_episode
    from sim.env import CrowdNavEnv
    from sim.observation import SEARCH_WAYPOINT_M

    room, arena = CrowdNavEnv(scenario="room_static"), CrowdNavEnv(scenario="dynamic8")
    assert teacher_for(room, True, search="auto").config.search_mode == "waypoint"
    assert teacher_for(arena, True, search="auto").config.search_mode == "spin_then_waypoint"
    room.reset(seed=0)
    x, y, yaw = room.world.robot_pose
    start = room.privileged_state()
    np.testing.assert_allclose(start["search_waypoint_xy"], [x + SEARCH_WAYPOINT_M * np.cos(yaw),
                                                               y + SEARCH_WAYPOINT_M * np.sin(yaw)], atol=1e-6)
    # Room episode 0: the target stands behind the pedestrians, out of sight from the start.
    assert not start["target_found"]
    assert run_episode(room, make_controller("teacher-fov:search"), 0, 0).outcome == "timeout"
    assert run_episode(room, make_controller("teacher-fov:search=auto"), 0, 0).outcome == "success"


def _tiny(**changes) -> DistillConfig:
    base = DistillConfig(scenarios=("static4",), rounds=2, steps_per_round=60, updates_per_round=3, batch_size=16,
                         capacity=1000, eval_episodes=1, eval_scenario="static4", num_threads=1)
    return dataclasses.replace(base, **changes)


def test_a_resumed_distillation_ends_exactly_where_an_unbroken_one_does(tmp_path) -> None:
    unbroken = Distiller(_tiny(), tmp_path / "unbroken")
    unbroken.run()
    first = Distiller(_tiny(rounds=1), tmp_path / "broken")
    first.run()
    for name in ("distill_checkpoint.pt", "dataset.npz"):
        assert (tmp_path / "broken" / name).is_file()
    resumed = Distiller(_tiny(), tmp_path / "broken", resume=True)
    assert resumed.next_round == 1 and resumed.data.size == first.data.size
    summary = resumed.run()
    assert summary["rounds_done"] == 2 and summary["stopped_by"] == "rounds"
    assert resumed.data.size == unbroken.data.size
    for key, array in unbroken.data.arrays.items():
        assert np.array_equal(array, resumed.data.arrays[key]), key
    for a, b in zip(unbroken.agent.actor.parameters(), resumed.agent.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    rows = (tmp_path / "broken" / "distill_log.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["round", "0", "1"], "the log goes on, one row a round"
    # The checkpoint is a policy file too.
    assert load_agent(tmp_path / "broken" / "distill_checkpoint.pt")[0] == "san-td3"


def test_resume_refuses_changed_settings_and_a_folder_without_a_checkpoint(tmp_path) -> None:
    Distiller(_tiny(rounds=1), tmp_path / "a").run()
    with pytest.raises(ValueError, match="steps_per_round: the run has 60, now 99"):
        Distiller(_tiny(steps_per_round=99), tmp_path / "a", resume=True)
    with pytest.raises(ValueError, match="no distill_checkpoint.pt"):
        Distiller(_tiny(), tmp_path / "empty", resume=True)
    more = Distiller(_tiny(rounds=3, num_threads=2), tmp_path / "a", resume=True)  # rounds and threads may change
    assert more.next_round == 1
    # A checkpoint from before a setting existed was trained with that setting's default.
    path = tmp_path / "a" / "distill_checkpoint.pt"
    data = torch.load(path, weights_only=False)
    del data["distill"]["config"]["near_weight"]
    torch.save(data, path)
    assert Distiller(_tiny(), tmp_path / "a", resume=True).next_round == 1
    with pytest.raises(ValueError, match="near_weight: the run has 1.0, now 3.0"):
        Distiller(_tiny(near_weight=3.0), tmp_path / "a", resume=True)


def test_dataset_from_starts_a_run_with_the_newest_samples_of_an_earlier_one(tmp_path) -> None:
    earlier = Distiller(_tiny(rounds=1, capacity=50), tmp_path / "a")
    earlier.run()  # 60 steps into 50 slots: the ring wrapped, its oldest sample sits at the write position
    assert earlier.data.size == 50 and earlier.data.cursor != 0
    chronological = (np.arange(50) + earlier.data.cursor) % 50
    seeded = Distiller(_tiny(capacity=30, dataset_from=str(tmp_path / "a")), tmp_path / "b")
    assert seeded.data.size == 30 and seeded.data.cursor == 0
    newest = chronological[-30:]
    for key in ("depth", "label", "target"):
        assert np.array_equal(seeded.data.arrays[key][:30], earlier.data.arrays[key][newest]), key
    roomy = Distiller(_tiny(capacity=200, dataset_from=str(tmp_path / "a" / "dataset.npz")), tmp_path / "c")
    assert roomy.data.size == 50 and roomy.data.cursor == 50
    assert np.array_equal(roomy.data.arrays["label"][:50], earlier.data.arrays["label"][chronological])


def test_dataset_from_refuses_samples_the_student_cannot_use(tmp_path) -> None:
    Distiller(_tiny(rounds=1), tmp_path / "plain").run()
    with pytest.raises(ValueError, match="lacks depth_history .its student had no depth memory"):
        Distiller(_tiny(depth_memory=True, dataset_from=str(tmp_path / "plain")), tmp_path / "b")
    with pytest.raises(ValueError, match="no dataset.npz there"):
        Distiller(_tiny(dataset_from=str(tmp_path / "nowhere")), tmp_path / "c")
    broken = tmp_path / "broken.npz"
    broken.write_bytes((tmp_path / "plain" / "dataset.npz").read_bytes()[:5000])  # a copy cut short
    with pytest.raises(ValueError, match="not a dataset sanav wrote"):
        Distiller(_tiny(dataset_from=str(broken)), tmp_path / "d")
    (tmp_path / "plain" / "distill_checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a distillation checkpoint"):
        Distiller(_tiny(), tmp_path / "plain", resume=True)


def test_distill_cli_resumes_and_refuses_a_changed_run_with_a_message(tmp_path) -> None:
    from typer.testing import CliRunner

    from robot.cli import app

    args = ["distill", "--run-dir", str(tmp_path / "run"), "--rounds", "1", "--steps-per-round", "40",
            "--updates-per-round", "2", "--eval-episodes", "1", "--capacity", "500"]
    runner = CliRunner()
    assert runner.invoke(app, args).exit_code == 0
    again = runner.invoke(app, [*args[:4], "2", *args[5:], "--resume"])
    assert again.exit_code == 0, again.output
    assert (tmp_path / "run" / "distill_log.csv").read_text().count("\n") == 3
    changed = runner.invoke(app, [*args, "--seed", "5", "--resume"])
    assert changed.exit_code == 2 and "seed: the run has 0, now 5" in changed.output


def test_a_mirrored_sample_is_the_world_in_a_mirror_and_its_egocentric_map_mirrors_too() -> None:
    from policy.distill import mirror_samples
    from policy.ego_memory import EGO_SECTORS, egocentric_memory
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="static4")
    obs, _info = env.reset(seed=3)
    rows = []
    for k in range(25):  # turning and creeping, so the dead reckoning has an arc to carry the points along
        obs, _r, terminated, truncated, _i = env.step(np.array([0.1, 0.8 if k % 10 < 6 else -0.5], np.float32))
        assert not (terminated or truncated)
        rows.append({key: np.array(value) for key, value in obs.items()})
    batch = {key: np.stack([row[key] for row in rows[-4:]]) for key in rows[0]}
    batch["target_memory"][:, 0] = 1.0
    batch["target_memory"][:, 2] = [0.3, -0.1, 0.0, 0.2]
    original = {key: value.copy() for key, value in batch.items()}
    label = np.array([[0.4, 1.0], [0.2, -0.5], [0.1, 0.0], [0.5, 0.3]], np.float32)
    regret = np.arange(4 * 3 * 5, dtype=np.float32).reshape(4, 3, 5)
    mirrored_rows = np.array([True, True, True, False])
    mirror_samples(batch, label, mirrored_rows, regret)

    assert np.array_equal(batch["depth"][0], original["depth"][0][:, ::-1])
    assert batch["target"][1, 1] == -original["target"][1, 1] and batch["target"][1, 0] == original["target"][1, 0]
    assert np.array_equal(batch["action_history"][2, :, 1], -original["action_history"][2, :, 1])
    assert np.array_equal(batch["action_history"][2, :, 0], original["action_history"][2, :, 0])
    assert batch["target_memory"][0, 2] == pytest.approx(-0.3) and batch["target_memory"][0, 1] == original["target_memory"][0, 1]
    assert label[0].tolist() == [pytest.approx(0.4), pytest.approx(-1.0)] and label[3].tolist() == [0.5, pytest.approx(0.3)]
    assert np.array_equal(regret[1], np.arange(15, 30, dtype=np.float32).reshape(3, 5)[:, ::-1])
    for key in batch:  # the row left alone is untouched
        assert np.array_equal(batch[key][3], original[key][3]), key

    def ego(b: dict[str, np.ndarray]) -> np.ndarray:
        return egocentric_memory(torch.as_tensor(b["depth_history"]), torch.as_tensor(b["action_history"]),
                                 torch.as_tensor(b["history_mask"])).numpy()

    before, after = ego(original), ego(batch)
    assert before[:3].max() > 0.3, "the robot saw something to remember"
    reflected = (-np.arange(EGO_SECTORS)) % EGO_SECTORS  # sector k (anticlockwise from ahead) <-> sector -k
    np.testing.assert_allclose(after[:3], before[:3][:, reflected], atol=1e-5)
    mirror_samples(batch, label, mirrored_rows, regret)  # twice: the sample itself again
    for key in batch:
        assert np.array_equal(batch[key], original[key]), key


def test_distill_mirrors_only_samples_taken_after_the_target_was_found(tmp_path) -> None:
    from policy.distill import rows_to_mirror

    with pytest.raises(ValueError, match="mirror_prob"):
        _tiny(mirror_prob=1.5)
    memory = np.zeros((4000, 4), np.float32)
    memory[::2, 0] = 1.0  # every other sample after the first sighting
    found = memory[:, 0] > 0.5
    rng = np.random.default_rng(0)
    assert np.array_equal(rows_to_mirror(memory, 1.0, rng), found)
    assert not rows_to_mirror(memory, 0.0, rng).any()
    half = rows_to_mirror(memory, 0.5, rng)
    assert not (half & ~found).any(), "a search step is never mirrored"
    assert 0.45 < half[found].mean() < 0.55
    distiller = Distiller(_tiny(mirror_prob=1.0, depth_memory=True), tmp_path / "m")
    distiller.collect(60, beta=1.0)
    found = distiller.data.arrays["target_memory"][:distiller.data.size, 0] > 0.5
    assert found.any() and (~found).any(), "the episodes searched before finding the target"
    assert distiller.train(2) > 0.0


def test_the_training_scripts_skip_a_finished_stage_and_resume_a_stopped_one(tmp_path) -> None:
    import subprocess
    from pathlib import Path

    lib = Path(__file__).resolve().parents[1] / "scripts" / "distill_stage.sh"

    def stage(run_dir: Path) -> str:
        script = f'sanav() {{ echo "ran: $*"; }}; source {lib}; distill_stage --run-dir {run_dir} --rounds 3'
        return subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True).stdout.strip()

    fresh, stopped, interrupted, done = (tmp_path / name for name in ("fresh", "stopped", "interrupted", "done"))
    for folder in (stopped, interrupted, done):
        folder.mkdir()
        (folder / "distill_checkpoint.pt").write_bytes(b"")
    (interrupted / "summary.json").write_text('{"stopped_by": "interrupted"}')
    (done / "summary.json").write_text('{"stopped_by": "rounds"}')
    assert stage(fresh) == f"ran: distill --run-dir {fresh} --rounds 3"
    assert stage(stopped) == f"ran: distill --run-dir {stopped} --rounds 3 --resume"
    assert stage(interrupted) == f"ran: distill --run-dir {interrupted} --rounds 3 --resume"
    assert stage(done) == f"{done}: done, skipped"
