"""The one `sanav` command line (design.md section 7)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, help="sanav: SAN-TD3 crowd navigation, sim to robot.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (report medians of several runs).")
app.add_typer(bench_app, name="bench")
console = Console()
err_console = Console(stderr=True)

def _default_policy() -> str:
    """The shipped SAN-TD3 policy when it is there, else the scripted baseline."""
    from policy.checkpoint import SHIPPED_POLICY

    return str(SHIPPED_POLICY) if SHIPPED_POLICY.is_file() else "scripted"


DEFAULT_POLICY = "shipped"
"""'shipped' resolves to policy/shipped/san_td3.pt (or the scripted baseline if it is absent)."""


def _resolve_policy(policy: str) -> str:
    return _default_policy() if policy in ("shipped", "auto") else policy


def _interrupt_on_sigterm() -> None:
    """SIGTERM (a service manager's or `kill`'s stop) and SIGINT both raise KeyboardInterrupt, so a command cleans
    up exactly as on Ctrl-C; SIGINT explicitly, because a shell starts background jobs with it ignored."""
    import signal

    def on_sigterm(_signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {message}", soft_wrap=True, highlight=False)
    raise typer.Exit(code)


def _scenario_or_exit(name: str):
    from sim.scenarios import ScenarioError, load_scenario

    try:
        return load_scenario(name)
    except ScenarioError as exc:
        _fail(str(exc))


def _frame_size_or_exit(text: str) -> tuple[int, int]:
    from sim.d435 import parse_frame_size

    try:
        return parse_frame_size(text)
    except ValueError as exc:
        _fail(f"--camera: {exc}")


@app.command()
def scenarios() -> None:
    """List the built-in scenarios (a TOML file with the same keys defines your own)."""
    from sim.scenarios import BUILTIN

    table = Table(title="sanav scenarios")
    for col in ("name", "arena", "obstacles", "motion", "description"):
        table.add_column(col)
    for s in BUILTIN.values():
        o = s.obstacles
        table.add_row(
            s.name, f"{s.arena_x_m:g} x {s.arena_y_m:g} m", f"{o.count} x r{o.radius_m:g} h{o.height_m:g}", o.motion,
            s.description,
        )
    console.print(table)


def _summary_table(summary: dict) -> Table:
    def ci(key: str) -> str:
        lo, hi = summary[key]
        return f"[{lo:.3f}, {hi:.3f}]"

    def num(key: str, fmt: str = "{:.3f}") -> str:
        value = summary.get(key)
        return "-" if value is None else fmt.format(value)

    table = Table(title=f"{summary['scenario']} - {summary['policy']} - {summary['episodes']} episodes, seed {summary['seed']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("95% interval", justify="right")
    table.add_row("success rate", num("success_rate"), ci("success_ci95"))
    table.add_row("collision rate", num("collision_rate"), ci("collision_ci95"))
    table.add_row("  obstacle / wall", f"{summary['collision_obstacle_rate']:.3f} / {summary['collision_wall_rate']:.3f}", "")
    table.add_row("timeout rate", num("timeout_rate"), ci("timeout_ci95"))
    table.add_row("mean time on success (s)", num("mean_time_s", "{:.2f}"), "")
    table.add_row("mean path on success (m)", num("mean_path_length_m", "{:.2f}"), "")
    table.add_row("SPL", num("spl"), "")
    table.add_row("mean minimum clearance (m)", num("mean_min_clearance_m"), "")
    table.add_row("target in view (fraction of steps)", num("target_in_view_fraction"), "")
    table.add_row("jerk RMS (m/s^3)", num("jerk_rms_mps3", "{:.2f}"), "")
    breakdown = summary.get("collision_breakdown")
    if breakdown and breakdown["obstacle_collisions"]:
        table.add_row("obstacle hits: in view / unseen <= 1 s / longer",
                      f"{breakdown['in_view_at_contact']} / {breakdown['out_of_view_up_to_1s']} / "
                      f"{breakdown['out_of_view_over_1s_or_never']}", "")
        table.add_row("  median |bearing| (deg) / obstacle faster",
                      f"{breakdown['median_abs_bearing_deg']:.0f} / {breakdown['obstacle_closing_faster']}", "")
    if summary.get("time_within_1.2m_s"):
        table.add_row("time within 0.45 m / 1.2 m of a pedestrian (s)", f"{num('time_within_0.45m_s', '{:.2f}')} / {num('time_within_1.2m_s', '{:.2f}')}", "")
    return table


@app.command()
def sim(
    scenario: Annotated[str, typer.Option(help="Built-in scenario name or a TOML file.")] = "dynamic8",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes; episode i uses seed + i.")] = 3,
    seed: Annotated[int, typer.Option()] = 0,
    policy: Annotated[str | None, typer.Option(help="'scripted', a checkpoint path, or the shipped policy.")] = None,
    viewer: Annotated[str, typer.Option(help="none, or web: rerun's web viewer on 127.0.0.1.")] = "none",
    record: Annotated[Path | None, typer.Option(help="Record the dashboard to this .rrd file.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the summary as JSON here.")] = None,
    log_dir: Annotated[Path | None, typer.Option(help="Folder for the nodes' logs (default: a temp folder).")] = None,
) -> None:
    """The whole stack as processes over zenoh with fake drivers: router, sim world, safety, policy, dashboard."""
    from policy.evaluation import write_json
    from robot.stack import NodeDied, Stack, summarise_stack

    _scenario_or_exit(scenario)
    if viewer not in ("none", "web"):
        _fail(f"--viewer {viewer!r}: expected none or web")
    policy = _resolve_policy(policy or "shipped")
    if policy != "scripted" and not Path(policy).is_file():
        _fail(f"policy {policy}: no such checkpoint file")
    stack = Stack(scenario, policy, viewer=viewer, record=record, log_dir=log_dir)
    console.print(f"sanav sim: {scenario}, {episodes} episodes from seed {seed}; router {stack.router}; "
                  f"node logs in {stack.log_dir}", highlight=False, soft_wrap=True)

    def report(r) -> None:
        if r.index == 0:  # every node is up by the first outcome: say how they are scheduled
            priorities = stack.realtime_priorities()
            said = ", ".join(f"{name} {p}" for name, p in priorities.items() if p) or "none (ordinary priority)"
            console.print(f"real-time priority (SCHED_FIFO): {said}", highlight=False, soft_wrap=True)
        world = f" (world: {r.world_outcome})" if r.world_outcome and r.world_outcome != "aborted" else ""
        console.print(f"episode {r.index + 1:3d} seed {r.seed}: {r.outcome:9s}{world} {r.time_s:5.1f} s, "
                      f"min clearance {r.min_clearance_m:.2f} m  {r.supervisor_reason}", highlight=False)

    _interrupt_on_sigterm()
    code = 0
    try:
        stack.start()
        if viewer == "web":
            console.print("dashboard: rerun web viewer on http://127.0.0.1:9090 (see the dashboard log for the URL)")
        records = stack.run_episodes(episodes, seed, on_episode=report)
    except NodeDied as exc:
        err_console.print(f"[bold red]error:[/] {exc}", soft_wrap=True, highlight=False)
        code = 1
        records = stack.records
    except KeyboardInterrupt:
        err_console.print("interrupted: stopping every node")
        code = 130
        records = stack.records
    finally:
        stack.stop()
    if records:
        summary = summarise_stack(records, scenario, policy, seed)
        lo, hi = summary["success_ci95"]
        console.print(
            f"summary: success {summary['success_rate']:.3f} [{lo:.3f}, {hi:.3f}], collision "
            f"{summary['collision_rate']:.3f}, timeout/other {summary['timeout_rate']:.3f} over {len(records)} episodes"
        )
        if json_path:
            write_json(summary, json_path)
    raise typer.Exit(code)


@app.command("eval")
def eval_cmd(
    scenario: Annotated[str, typer.Option(help="Built-in scenario name or a TOML file.")] = "dynamic8",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes; episode i uses seed + i.")] = 200,
    seed: Annotated[int, typer.Option(help="Base seed.")] = 0,
    policy: Annotated[str, typer.Option(help="'shipped', 'scripted', a checkpoint path, or 'teacher' / 'teacher-fov' (the privileged planner; options as :gap=0.2,memory=2.0,crossing=full), or 'teacher-memory' (that planner on the robot's depth memory; :gap=M,steps=N,spread=V).")] = DEFAULT_POLICY,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the summary as JSON here.")] = None,
    plot: Annotated[Path | None, typer.Option(help="Write a trajectory plot (PNG) of the first episodes.")] = None,
    plot_episodes: Annotated[int, typer.Option(help="Episodes drawn in the plot.")] = 8,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    noise: Annotated[bool, typer.Option(help="D435 depth noise and holes on/off.")] = True,
    latency: Annotated[float, typer.Option(help="Actuation latency in seconds (robustness rows).")] = 0.0,
    supervisor: Annotated[bool, typer.Option(help="Gate commands through the safety supervisor, as `sanav sim` does.")] = False,
    pipeline: Annotated[bool, typer.Option(help="Cone detector on rendered frames, as the policy service (slower).")] = False,
    proposal_latency: Annotated[float, typer.Option(help="With --supervisor: seconds from frame to the proposal at the gate.")] = 0.0,
    camera: Annotated[str | None, typer.Option(help="With --pipeline: frame size WxH (default: the sim profile's).")] = None,
) -> None:
    """Fast in-process benchmark of a controller on a scenario."""
    from tqdm import tqdm

    from policy.evaluation import evaluate, plot_trajectories, summarise, write_json
    from sim.d435 import D435Config
    from sim.world import WorldConfig

    _scenario_or_exit(scenario)
    policy = _resolve_policy(policy)
    if policy.partition(":")[0] in ("teacher", "teacher-fov", "teacher-memory"):
        from policy.evaluation import make_controller

        try:
            make_controller(policy)  # a planner spec: parsed here, so a bad option fails before any episode
        except ValueError as exc:
            _fail(f"policy {policy}: {exc}")
    elif policy != "scripted":
        from policy.checkpoint import CheckpointError, load_agent

        if not Path(policy).is_file():
            _fail(f"policy {policy}: no such checkpoint file (use 'scripted' for the baseline controller)")
        try:
            load_agent(policy)
        except CheckpointError as exc:
            _fail(str(exc))
    pipeline_camera = None
    if camera is not None:
        if not pipeline:
            _fail("--camera sizes the rendered frames of --pipeline; add --pipeline")
        pipeline_camera = _frame_size_or_exit(camera)
    env_kwargs = {}
    if not noise:
        env_kwargs["camera"] = D435Config().noiseless()
    if latency:
        env_kwargs["world"] = WorldConfig(actuation_latency_s=latency)
    with tqdm(total=episodes, desc=f"eval {scenario}", unit="ep", file=sys.stderr) as bar:
        results = evaluate(
            scenario, policy, episodes, seed=seed, workers=workers, env_kwargs=env_kwargs,
            record_first=plot_episodes if plot else 0, progress=bar.update, supervised=supervisor,
            pipeline=pipeline, proposal_latency_s=proposal_latency, pipeline_camera=pipeline_camera,
        )
    summary = summarise(results, scenario, policy, seed)
    summary["noise"] = noise
    summary["actuation_latency_s"] = latency
    summary["supervisor"] = supervisor
    summary["pipeline"] = pipeline
    if pipeline:
        from policy.pipeline_eval import SIM_CAMERA

        summary["pipeline_camera"] = list(pipeline_camera or (SIM_CAMERA.width, SIM_CAMERA.height))
    summary["proposal_latency_s"] = proposal_latency if supervisor else None
    console.print(_summary_table(summary))
    if json_path:
        write_json(summary, json_path)
        console.print(f"wrote {json_path}")
    if plot:
        plot_trajectories(results, scenario, plot)
        console.print(f"wrote {plot}")


PAPER_SCENARIOS = ["static4", "dynamic4", "dynamic8", "dynamic12", "crossing4", "crossing8", "crossing12",
                   "room_static", "room_crossing", "room_toward"]


@app.command("eval-all")
def eval_all(
    policy: Annotated[str, typer.Option(help="'shipped', 'scripted' or a checkpoint path.")] = DEFAULT_POLICY,
    episodes: Annotated[int, typer.Option(min=1)] = 200,
    seed: Annotated[int, typer.Option()] = 0,
    out: Annotated[Path | None, typer.Option(help="Folder for one JSON per scenario and table.md.")] = None,
    workers: Annotated[int, typer.Option(min=1)] = 2,
    scenario: Annotated[list[str] | None, typer.Option(help="Scenarios (default: the paper's ten).")] = None,
    supervisor: Annotated[bool, typer.Option(help="Gate commands through the safety supervisor, as `sanav sim` does.")] = False,
) -> None:
    """Evaluate one controller on every paper scenario and print a markdown table (the README's tables)."""
    from tqdm import tqdm

    from policy.evaluation import RESULT_TABLE_HEADER, evaluate, result_row, summarise, write_json

    names = scenario or PAPER_SCENARIOS
    policy = _resolve_policy(policy)
    rows = [RESULT_TABLE_HEADER]
    for name in names:
        _scenario_or_exit(name)
        with tqdm(total=episodes, desc=f"eval {name}", unit="ep", file=sys.stderr) as bar:
            results = evaluate(name, policy, episodes, seed=seed, workers=workers, progress=bar.update,
                               supervised=supervisor)
        summary = summarise(results, name, policy, seed)
        summary["supervisor"] = supervisor
        if out:
            write_json(summary, out / f"{name}.json")
        rows.append(result_row(summary))
    table = "\n".join(rows)
    console.print(table, highlight=False, soft_wrap=True)
    if out:
        (out / "table.md").write_text(f"policy: {policy}, seed {seed}\n\n{table}\n")


@app.command()
def compare(
    a: Annotated[Path, typer.Argument(help="Evaluation JSON (sanav eval --json) or folder (sanav eval-all --out): A.")],
    b: Annotated[Path, typer.Argument(help="The same for B, run with the same seed and episodes.")],
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the comparison as JSON here.")] = None,
) -> None:
    """Pair two evaluations episode by episode: where only one succeeded, and the exact McNemar p-value."""
    from dataclasses import asdict

    from policy.compare import CompareError, compare_paths

    try:
        results = compare_paths(a, b)
    except CompareError as exc:
        _fail(str(exc))
    rows = ["| scenario | A success | B success | A only | B only | McNemar p | episodes |",
            "|---|---|---|---|---|---|---|"]
    rows += [f"| {r.scenario} | {r.a_success:.3f} | {r.b_success:.3f} | {r.a_only} | {r.b_only} | "
             f"{r.p_value:.3f} | {r.episodes} |" for r in results]
    console.print(f"A: {a}\nB: {b}\n" + "\n".join(rows), highlight=False, soft_wrap=True)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"a": str(a), "b": str(b), "rows": [asdict(r) for r in results]}, indent=2))


@app.command("render-scenarios")
def render_scenarios(
    out: Annotated[Path, typer.Option(help="Output folder for the PNGs.")] = Path("docs/scenarios"),
    names: Annotated[list[str] | None, typer.Argument(help="Scenarios (default: all built-ins).")] = None,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Write a PNG per scenario: top-down view, the camera's RGB and its depth."""
    from sim.render import render_scenario_png
    from sim.scenarios import BUILTIN

    for name in names or list(BUILTIN):
        _scenario_or_exit(name)
        path = render_scenario_png(name, out / f"{Path(name).stem}.png", seed=seed)
        console.print(f"wrote {path}")


@app.command()
def train(
    config: Annotated[Path | None, typer.Option(help="TOML file with TrainConfig keys.")] = None,
    run_dir: Annotated[Path, typer.Option(help="Run folder: checkpoints, logs, learning curve.")] = Path("runs/san_td3"),
    scenario: Annotated[str | None, typer.Option()] = None,
    algo: Annotated[str | None, typer.Option(help="san-td3 (default), td3 (no SAN) or dqn-san.")] = None,
    steps: Annotated[int | None, typer.Option(help="Total environment steps.")] = None,
    hours: Annotated[float | None, typer.Option(help="Stop cleanly after this wall-clock budget.")] = None,
    seed: Annotated[int | None, typer.Option()] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --run-dir.")] = False,
    init_from: Annotated[Path | None, typer.Option(help="Start from this policy's encoder and actor.")] = None,
) -> None:
    """Train SAN-TD3 (or an ablation) with checkpoints, evaluation, a CSV log and a learning curve."""
    from policy.trainer import Trainer, load_train_config

    if config is not None and not config.is_file():
        _fail(f"train config {config}: no such file")
    try:
        cfg = load_train_config(config, scenario=scenario, algo=algo, total_steps=steps, hours=hours, seed=seed,
                                init_from=str(init_from) if init_from else None)
    except (ValueError, TypeError) as exc:
        _fail(str(exc))
    _scenario_or_exit(cfg.scenario)
    try:
        trainer = Trainer(cfg, run_dir, resume=resume)
    except (FileNotFoundError, ValueError) as exc:  # CheckpointError is a ValueError
        _fail(str(exc))
    _interrupt_on_sigterm()  # a kill or Ctrl-C saves a checkpoint where the run stands (`stopped_by: interrupted`)
    result = trainer.run()
    console.print(result)
    console.print(f"policy: {run_dir / 'policy.pt'}; learning curve: {run_dir / 'learning_curve.png'}")


@app.command()
def distill(
    run_dir: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/distill"),
    rounds: Annotated[int, typer.Option(help="DAgger rounds.")] = 12,
    steps_per_round: Annotated[int, typer.Option(help="Environment steps collected per round.")] = 12_000,
    updates_per_round: Annotated[int, typer.Option(help="Behaviour-cloning updates per round.")] = 1500,
    hours: Annotated[float | None, typer.Option(help="Stop after this wall-clock budget.")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    num_threads: Annotated[int, typer.Option(help="torch threads (1 on a busy machine).")] = 1,
    fov_aware_teacher: Annotated[bool, typer.Option(help="Teacher plans only around obstacles the camera saw lately.")] = False,
    full_teacher_for_crossing: Annotated[bool, typer.Option(help="With --fov-aware-teacher: full information where obstacles cross the path.")] = False,
    teacher_gap: Annotated[float | None, typer.Option(help="The teacher's safety gap in m (default 0.12).")] = None,
    teacher_gap_large: Annotated[float | None, typer.Option(help="Its safety gap in the rooms (arenas over 6 m; default: --teacher-gap).")] = None,
    teacher_memory: Annotated[float | None, typer.Option(help="How long the FOV-aware teacher remembers what it saw, s (default 1.5).")] = None,
    teacher_belief: Annotated[float | None, typer.Option(help="The FOV-aware teacher plans obstacles out of view where it last saw them, their berth growing at this many m/s (default: at their true places).")] = None,
    teacher_velocity_decay: Annotated[float | None, typer.Option(help="The teacher plans Brownian obstacles moving on at their velocity fading with this time constant, s (the FOV-aware one's too; default: kept by the full teacher, standing for the FOV-aware one).")] = None,
    teacher_search: Annotated[bool, typer.Option(help="Until the robot has found the target, the teacher searches for it as the student must.")] = False,
    teacher_search_mode: Annotated[str, typer.Option(help="With --teacher-search: spin (turn on the spot), waypoint (drive to the target memory's search waypoint 7 m ahead, then spin), spin_then_waypoint, or auto (waypoint in rooms, spin_then_waypoint in small arenas).")] = "spin",
    init_from: Annotated[Path | None, typer.Option(help="Start the student from this san-td3 checkpoint.")] = None,
    beta: Annotated[str | None, typer.Option(help="Teacher share per round, comma-separated (default 1,.5,.3,.2,.1).")] = None,
    depth_memory: Annotated[bool, typer.Option(help="The student's SAN also reads each step's depth profile (grown from --init-from).")] = False,
    ego_memory: Annotated[bool, typer.Option(help="The student's SAN also reads an egocentric map of the last frames built from the profiles and its actions (implies --depth-memory).")] = False,
    ego_steps: Annotated[int, typer.Option(help="With --ego-memory: frames it remembers, 1-20 (15: 1.5 s).")] = 15,
    ego_recency: Annotated[bool, typer.Option(help="With --ego-memory: the map also says how lately each direction was seen.")] = False,
    ego_tracking: Annotated[bool, typer.Option(help="With --ego-memory: a second map carries each remembered obstacle forward by its tracked velocity.")] = False,
    ego_carve: Annotated[bool, typer.Option(help="With --ego-memory: leave out remembered points a later frame saw through (their obstacle moved on), so a walker is not a trail.")] = False,
    target_memory: Annotated[bool, typer.Option(help="The student also reads where the target was last seen, carried by its actions (implies --depth-memory).")] = False,
    lr: Annotated[float, typer.Option(help="Adam learning rate of the student.")] = 3e-4,
    lr_schedule: Annotated[str, typer.Option(help="constant, or cosine: each round anneals the rate to 5 % of it, so every saved round ends a cycle.")] = "constant",
    near_weight: Annotated[float, typer.Option(help="Loss weight of samples within 0.5 m of an obstacle (1: all alike).")] = 1.0,
    regret_weight: Annotated[float, typer.Option(help="Weight of the teacher's regret of the student's command in the loss (0: off).")] = 0.0,
    eval_episodes: Annotated[int, typer.Option(help="dynamic12 episodes that judge each round (best_policy.pt).")] = 30,
    mirror: Annotated[float, typer.Option(help="Share of each batch seen mirrored left to right, after the target was found (0: off).")] = 0.0,
    grid_actions: Annotated[bool, typer.Option(help="The student picks among the teacher's 6 x 13 commands (trained by cross-entropy) instead of regressing a command.")] = False,
    grid_without_stop: Annotated[bool, typer.Option(help="With --grid-actions: the student never acts with the standing stop (v = 0, w = 0), which it would copy from the teacher and never leave.")] = False,
    grid_soft_temperature: Annotated[float, typer.Option(help="With --grid-actions, above 0: the cross-entropy target is softmax(-regret / T) over the teacher's grid instead of its one pick (0).")] = 0.0,
    command_clearance: Annotated[bool, typer.Option(help="With --grid-actions: the actor also reads how close each command would pass to the depth points the robot remembers (the teacher's gap test on its own memory; needs --ego-memory or --depth-memory).")] = False,
    surround_weight: Annotated[float, typer.Option(help="Weight of an auxiliary loss: a readout of the student's features predicts how near the obstacles its teacher plans round are, in 36 directions (0: off; a training aid, not in the saved policy).")] = 0.0,
    capacity: Annotated[int, typer.Option(help="Samples the aggregated dataset keeps (the oldest go first).")] = 400_000,
    save_dataset: Annotated[bool, typer.Option(help="Write dataset.npz to the run folder each round (about 4.7 KB a sample), so --resume keeps every label.")] = True,
    dataset_from: Annotated[Path | None, typer.Option(help="Start with the dataset of an earlier run (its folder or dataset.npz): a continuation grows it.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --run-dir from its last whole round (same settings; --rounds, --hours, --num-threads may change).")] = False,
) -> None:
    """Distil the privileged teacher into the depth student (DAgger): the fast variant of the shipped policy."""
    from policy.distill import DistillConfig, Distiller
    from policy.ego_memory import EGO_SECTORS

    extra = {"beta_schedule": tuple(float(b) for b in beta.split(","))} if beta else {}
    try:
        cfg = DistillConfig(rounds=rounds, steps_per_round=steps_per_round, updates_per_round=updates_per_round,
                            hours=hours, seed=seed, num_threads=num_threads, fov_aware_teacher=fov_aware_teacher,
                            full_teacher_for_crossing=full_teacher_for_crossing, teacher_gap_m=teacher_gap,
                            teacher_gap_large_m=teacher_gap_large,
                            teacher_memory_s=teacher_memory, teacher_belief_mps=teacher_belief,
                            teacher_velocity_decay_s=teacher_velocity_decay, teacher_search=teacher_search, teacher_search_mode=teacher_search_mode, init_from=str(init_from) if init_from else None,
                            depth_memory=depth_memory or ego_memory or target_memory, target_memory=target_memory,
                            ego_sectors=EGO_SECTORS if ego_memory else 0, ego_steps=ego_steps, ego_recency=ego_recency,
                            ego_tracking=ego_tracking, ego_carve=ego_carve,
                            lr=lr, lr_schedule=lr_schedule, near_weight=near_weight, regret_weight=regret_weight,
                            eval_episodes=eval_episodes, capacity=capacity, save_dataset=save_dataset, mirror_prob=mirror,
                            grid_actions=grid_actions, grid_without_stop=grid_without_stop,
                            grid_soft_temperature=grid_soft_temperature, command_clearance=command_clearance,
                            surround_weight=surround_weight,
                            dataset_from=str(dataset_from) if dataset_from else None, **extra)
        distiller = Distiller(cfg, run_dir, resume=resume)
    except ValueError as exc:
        _fail(f"distill: {exc}")
    _interrupt_on_sigterm()
    console.print(distiller.run())


@app.command()
def finetune(
    run_dir: Annotated[Path, typer.Option(help="Run folder: policy.pt, iterN_policy.pt, ppo_log.csv, ppo_checkpoint.pt.")] = Path("runs/ppo"),
    init_from: Annotated[Path, typer.Option(help="The grid student to fine-tune (sanav distill --grid-actions); also the KL anchor.")] = Path("policy/shipped/san_td3.pt"),
    iterations: Annotated[int, typer.Option(help="PPO iterations (each: --rollout-steps per scenario slot, then the updates).")] = 1000,
    hours: Annotated[float | None, typer.Option(help="Stop after this wall-clock budget.")] = None,
    seed: Annotated[int, typer.Option()] = 0,
    slots: Annotated[str | None, typer.Option(help="Comma-separated scenarios stepped side by side, one env each (a scenario named twice gets twice the steps); default: 3 x dynamic12, 3 x dynamic8, 2 x dynamic4, static4, room_static, crossing8, room_crossing.")] = None,
    rollout_steps: Annotated[int, typer.Option(help="Steps per env per iteration.")] = 256,
    lr: Annotated[float, typer.Option(help="Adam rate of the student (encoder and actor).")] = 1e-5,
    kl_weight: Annotated[float, typer.Option(help="Weight of the KL pull towards --init-from (0: off).")] = 0.05,
    temperature: Annotated[float, typer.Option(help="The student acts by sampling softmax(scores / T) while it learns.")] = 0.5,
    reward: Annotated[str, typer.Option(help="paper (the env's reward, sim/reward.py) or progress (its step, progress and terminal terms only).")] = "paper",
    collision_reward: Annotated[float | None, typer.Option(help="Terminal reward of a collision in place of sim/reward.py's -30 (lower: crashes weigh more against the time a detour takes).")] = None,
    danger_weight: Annotated[float, typer.Option(help="Privileged shaping: penalty per step at full danger (policy/danger.py: by the true state, every command the base can reach comes within the collision gap in the next second); 0: off.")] = 0.0,
    num_threads: Annotated[int, typer.Option(help="torch threads of the updates.")] = 2,
    workers: Annotated[int, typer.Option(help="Processes that step the env slots (1: this one).")] = 2,
    eval_every: Annotated[int, typer.Option(help="Judge (and keep iterN_policy.pt) every N iterations; 0: never.")] = 10,
    resume: Annotated[bool, typer.Option(help="Continue the run in --run-dir (same settings; --iterations, --hours, --num-threads, --workers, --eval-every may change).")] = False,
) -> None:
    """Fine-tune a distilled grid student with PPO on the task's reward, an asymmetric critic and a KL pull."""
    from policy.ppo_finetune import DEFAULT_SLOTS, PpoConfig, PpoFinetuner

    if not init_from.is_file():
        _fail(f"finetune: --init-from {init_from}: no such file")
    try:
        chosen = tuple(s.strip() for s in slots.split(",")) if slots else DEFAULT_SLOTS
        cfg = PpoConfig(init_from=str(init_from), iterations=iterations, hours=hours, seed=seed, slots=chosen,
                        rollout_steps=rollout_steps, lr=lr, kl_weight=kl_weight, temperature=temperature, reward=reward,
                        collision_reward=collision_reward, danger_weight=danger_weight,
                        num_threads=num_threads, workers=min(workers, len(chosen)), eval_every=eval_every)
        for name in set(cfg.slots):
            _scenario_or_exit(name)
        finetuner = PpoFinetuner(cfg, run_dir, resume=resume)
    except ValueError as exc:
        _fail(f"finetune: {exc}")
    _interrupt_on_sigterm()
    console.print(finetuner.run())


@app.command("plot-runs")
def plot_runs_cmd(
    runs: Annotated[list[str], typer.Argument(help="LABEL=RUN_DIR[@MINUTES] (train, distill or finetune run folders; @ shifts the clock).")],
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("out/runs.png"),
) -> None:
    """One figure of several runs: evaluated success against wall-clock, training success against steps."""
    from policy.trainer import plot_runs

    pairs = []
    for item in runs:
        label, sep, rest = item.partition("=")
        folder, at, shift = rest.partition("@")
        try:
            offset = float(shift) if at else 0.0
        except ValueError:
            offset = None
        if not sep or not Path(folder).is_dir() or offset is None:
            _fail(f"{item!r}: expected LABEL=RUN_DIR[@MINUTES] with an existing folder")
        pairs.append((label, Path(folder), offset))
    console.print(f"wrote {plot_runs(pairs, out)}")


@app.command()
def export(
    policy: Annotated[Path, typer.Argument(help="A san-td3, td3 or san-td3-ensemble policy checkpoint.")],
    out: Annotated[Path, typer.Option(help="ONNX file to write.")] = Path("out/policy.onnx"),
) -> None:
    """Export the actor (CNN + SAN + head) to ONNX and check onnxruntime against torch."""
    import warnings

    from policy.checkpoint import CheckpointError
    from policy.export import compare_with_torch, export_onnx

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            path = export_onnx(policy, out)
    except CheckpointError as exc:
        _fail(str(exc))
    diff = compare_with_torch(policy, path)
    console.print(f"wrote {path}; onnxruntime vs torch max |difference| = {diff:.2e}")


@app.command()
def ensemble(
    members: Annotated[list[Path], typer.Argument(help="Two or more grid students (sanav distill --grid-actions) of one network.")],
    out: Annotated[Path, typer.Option(help="Policy file to write (sanav eval --policy, sanav sim --policy).")] = Path("out/ensemble.pt"),
) -> None:
    """Join grid students into one policy that acts on their mean command scores (policy/ensemble.py)."""
    from policy.checkpoint import CheckpointError
    from policy.ensemble import make_ensemble

    try:
        made = make_ensemble([str(m) for m in members], str(out))
    except CheckpointError as exc:
        _fail(str(exc))
    size_mb = out.stat().st_size / 1e6
    console.print(f"wrote {out}: {made.size} members, {size_mb:.1f} MB")


@app.command()
def node(
    name: Annotated[str, typer.Argument(help="Node name (safety, base, ultrasonic, realsense, sim_world, policy, ...).")],
    profile: Annotated[str, typer.Option(help="sim, real, hil, or a profile TOML file.")] = "sim",
    router: Annotated[str | None, typer.Option(help="Router endpoint, e.g. tcp/127.0.0.1:7447.")] = None,
    rate: Annotated[float | None, typer.Option(help="Loop rate in Hz (default: the profile's).")] = None,
) -> None:
    """Run one node of the stack in this process (what each systemd unit starts)."""
    from robot.runtime import ProfileError, run_named_node

    try:
        code = run_named_node(name, profile, router=router, rate_hz=rate)
    except (ProfileError, LookupError, ImportError) as exc:
        _fail(str(exc))
    raise typer.Exit(code)


@app.command()
def router(
    listen: Annotated[str, typer.Option(help="Loopback endpoint to listen on.")] = "tcp/127.0.0.1:7447",
) -> None:
    """Run a zenoh router (the robot-local hub every node connects to as a client)."""
    from robot.session import serve_router

    serve_router(listen)


@bench_app.command("transport")
def bench_transport_cmd(
    seconds: Annotated[float, typer.Option(help="Seconds per run.")] = 5.0,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Colour + depth 848x480 at 30 Hz through zenoh between processes: rate and latency p50/p99."""
    from robot.bench_transport import bench_camera_transport

    result = bench_camera_transport(seconds=seconds)
    console.print(result)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2, default=str))


@bench_app.command("sim")
def bench_sim(
    scenario: Annotated[str, typer.Option()] = "dynamic12",
    steps: Annotated[int, typer.Option(help="Steps per run.")] = 3000,
    runs: Annotated[int, typer.Option(help="Runs; the median is reported.")] = 5,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Environment steps per second on one core (depth, detection emulation and reward included)."""
    from sim.bench import bench_sim as run

    _scenario_or_exit(scenario)
    result = run(scenario=scenario, steps=steps, runs=runs)
    table = Table(title=f"sanav bench sim ({scenario}, one process)")
    table.add_column("measure")
    table.add_column("median", justify="right")
    table.add_column("runs", justify="right")
    for key, value in result.items():
        if isinstance(value, dict) and "median" in value:
            table.add_row(key, f"{value['median']:.1f}", ", ".join(f"{v:.0f}" for v in value["runs"]))
        elif isinstance(value, dict):  # the camera frame: back-to-back and paced, ms
            table.add_row(key, " / ".join(f"{v:.1f}" for v in value.values()), " / ".join(value))
    console.print(table)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2))


def _print_bench(title: str, result: dict, fmt: str = "{:.2f}") -> None:
    table = Table(title=title)
    table.add_column("measure")
    table.add_column("median", justify="right")
    table.add_column("runs", justify="right")
    for key, value in result.items():
        if isinstance(value, dict) and "median" in value:
            table.add_row(key, fmt.format(value["median"]), ", ".join(fmt.format(v) for v in value["runs"]))
        elif not isinstance(value, dict | list):
            table.add_row(key, str(value), "")
    console.print(table)


@bench_app.command("policy")
def bench_policy_cmd(
    runs: Annotated[int, typer.Option(help="Runs; the median is reported.")] = 5,
    threads: Annotated[int, typer.Option(help="torch threads.")] = 2,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """TD3 updates/s at batch 128 and 256, one decision's latency, the paper CNN's forward on 720x1280."""
    from policy.bench import bench_policy

    result = bench_policy(runs=runs, num_threads=threads)
    _print_bench("sanav bench policy (default config)", result)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2))


@bench_app.command("memory")
def bench_memory_cmd(
    scenario: Annotated[str, typer.Option()] = "crossing8",
    episodes: Annotated[int, typer.Option(min=1)] = 20,
    seed: Annotated[int, typer.Option()] = 0,
    policy: Annotated[str | None, typer.Option(help="The driving controller (default: the shipped policy).")] = None,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """How near the egocentric memory's points are to where obstacles out of view are now: as seen, and
    carried forward by the obstacle tracker (`--ego-tracking`)."""
    from policy.memory_bench import bench_memory

    _scenario_or_exit(scenario)
    result = bench_memory(scenario, episodes, seed=seed, policy=_resolve_policy(policy) if policy else None)
    table = Table(title=f"sanav bench memory ({scenario}, {episodes} episodes, seed {seed})")
    table.add_column("map")
    for column in ("obstacles scored", "median error (m)", "within 0.15 m", "within 0.3 m", "ghost share"):
        table.add_column(column, justify="right")
    for name in ("plain", "tracked"):
        row = result[name]
        table.add_row(name, f"{row['obstacles_scored']:.0f}", f"{row['median_error_m']:.3f}",
                      f"{row['within_0.15_m']:.3f}", f"{row['within_0.3_m']:.3f}", f"{row['ghost_share']:.3f}")
    console.print(table)
    velocity = result["tracker velocity"]
    console.print(f"tracker velocity on {velocity['points']:.0f} present-frame points on obstacles: median error "
                  f"{velocity['median_error_mps']:.3f} m/s (median true speed {velocity['median_true_speed_mps']:.3f} m/s)")
    if json_path:
        json_path.write_text(json.dumps(result, indent=2))


@bench_app.command("safety")
def bench_safety_cmd(
    trials: Annotated[int, typer.Option(help="Collision trials through real processes.")] = 200,
    kill_trials: Annotated[int, typer.Option(help="Policy-kill trials.")] = 10,
    approaches: Annotated[int, typer.Option(help="Simulated approaches for the 15 cm estimator's error.")] = 100,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Range-to-zero and policy-kill-to-zero latency at the base (real processes), and the success estimator's error."""
    from safety.bench import bench_safety_latency
    from safety.estimator_eval import evaluate_success_estimator

    estimator = evaluate_success_estimator(approaches)
    console.print({"success_estimator_vs_ground_truth": estimator})
    latency = bench_safety_latency(trials=trials, kill_trials=kill_trials)
    console.print({"latency": latency})
    if json_path:
        json_path.write_text(json.dumps({"estimator": estimator, "latency": latency}, indent=2, default=str))


@bench_app.command("stack")
def bench_stack_cmd(
    scenario: Annotated[str, typer.Option()] = "static4",
    episodes: Annotated[int, typer.Option(min=1)] = 5,
    policy: Annotated[str, typer.Option(help="'shipped', 'scripted' or a checkpoint path.")] = DEFAULT_POLICY,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
    camera: Annotated[str | None, typer.Option(help="Sim camera WxH instead of the profile's (e.g. 640x480).")] = None,
    realtime: Annotated[bool, typer.Option(help="The profile's SCHED_FIFO priorities ([realtime]); --no-realtime: all ordinary.")] = True,
) -> None:
    """Camera frame timestamp -> safe command at the base through every process: p50/p99, deadline share."""
    from robot.bench_stack import bench_stack_latency

    _scenario_or_exit(scenario)
    if camera is not None:
        _frame_size_or_exit(camera)
    result = bench_stack_latency(scenario, episodes, policy=_resolve_policy(policy), camera=camera, realtime=realtime)
    console.print(result)
    if json_path:
        json_path.write_text(json.dumps(result, indent=2))


@bench_app.command("detection")
def bench_detection_cmd(
    quick: Annotated[bool, typer.Option(help="The small frame set (seconds instead of a minute).")] = False,
    json_path: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Cone detector on MuJoCo frames (precision, recall, IoU, depth error by distance), and its latency."""
    from policy.detection.bench import run_detection_benchmarks
    from policy.detection.sim_eval import run_sim_detection_eval

    result = run_sim_detection_eval(quick=quick)
    for line in result["table"]:
        console.print(line, highlight=False, soft_wrap=True)
    timing = run_detection_benchmarks()
    console.print(timing)
    if json_path:
        result.pop("frames", None)
        json_path.write_text(json.dumps({"sim_eval": {k: v for k, v in result.items() if k != "table"},
                                         "timing": timing}, indent=2, default=str))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
