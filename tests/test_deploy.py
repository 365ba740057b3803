"""Deployment on the robot (deploy/): systemd units, the notify path, the TLS router's access control, the
zero-velocity stop command and install.sh, all without the robot.

- The units name /opt/sanav; `rendered_units` copies them with that prefix pointing at a folder whose
  `venv` is this checkout's virtual environment and whose `bin` is deploy/bin, so `systemd-analyze verify`
  finds every ExecStart binary. Nothing else in them is changed.
- The notify test runs a real node (`sanav node idle`) with a unit's Environment= and EnvironmentFile
  values, and WATCHDOG_USEC as systemd derives it from the unit's WatchdogSec, against a NOTIFY_SOCKET
  this test opens (tests/test_runtime.py's NotifySocket).
- The access-control test runs deploy/bin/sanav-router with deploy/zenoh/router.json5 on a random
  tls/127.0.0.1 port, with certificates made by deploy/bin/sanav-make-certs (openssl), and clients made
  from deploy/zenoh/client.json5.in.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import zenoh
from test_runtime import NotifySocket, wait_until

from drivers.can.codec import WHEEL_CMD, DecodedFrame, decode_message
from robot.runtime import NODE_FACTORIES, load_profile
from robot.session import free_tcp_port, router_in_process
from robot.topics import CMD_SAFE, HEARTBEAT, TOPICS, liveliness_key

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNITS = DEPLOY / "systemd"
PREFIX = "/opt/sanav"
VENV = Path(sys.executable).parent.parent
NODES = ("base", "ultrasonic", "realsense", "safety", "policy", "dashboard")
DRIVERS = ("base", "ultrasonic", "realsense")
ROBOT_NODES = ("safety", "base", "ultrasonic", "realsense", "policy")
RATE_KEYS = {
    "base": "base_hz",
    "ultrasonic": "ultrasonic_hz",
    "realsense": "camera_hz",
    "safety": "safety_hz",
    "policy": "policy_hz",
}
ROBOT = "burger"
SIM_ONLY = {"episode", "episode/request", "sim/truth", "debug/sim_world"}
"""Topics of the simulator's world: nobody on the robot publishes them."""


# --- unit files ---------------------------------------------------------------------------------------------


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """Section -> key -> values (keys such as Environment= and After= repeat; a trailing \\ continues)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text().replace("\\\n", " ").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path}: {line!r} outside a section"
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit.get(section, {}).get(key, [])
    assert len(values) == 1, f"[{section}] {key}: {values}"
    return values[0]


def timespan_s(value: str) -> float:
    """systemd's time span for the forms our units use: '2', '2s', '500ms', '1min'."""
    match = re.fullmatch(r"([0-9.]+)\s*(ms|s|sec|min)?", value)
    assert match, value
    scale = {"ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, None: 1.0}[match[2]]
    return float(match[1]) * scale


def env_file(path: Path) -> dict[str, str]:
    values = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key] = value
    return values


def unit_environment(unit: dict[str, dict[str, list[str]]]) -> dict[str, str]:
    """What systemd gives the service: its EnvironmentFile (the shipped sanav.env) then Environment= lines."""
    assert one(unit, "Service", "EnvironmentFile") == "/etc/sanav/sanav.env"
    env = env_file(DEPLOY / "sanav.env")
    for assignment in unit["Service"].get("Environment", []):
        key, _, value = assignment.partition("=")
        env[key] = value
    return env


def node_unit(node: str) -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNITS / f"sanav-{node}.service")


@pytest.fixture(scope="module")
def rendered_units(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The units with /opt/sanav pointing at a prefix that exists here (venv: this venv, bin: deploy/bin)."""
    base = tmp_path_factory.mktemp("units")
    prefix = base / "prefix"
    prefix.mkdir()
    (prefix / "venv").symlink_to(VENV)
    (prefix / "bin").symlink_to(DEPLOY / "bin")
    out = base / "system"
    out.mkdir()
    for unit in UNITS.iterdir():
        (out / unit.name).write_text(unit.read_text().replace(f"{PREFIX}/", f"{prefix}/"))
    return out


def test_every_unit_passes_systemd_analyze_verify(rendered_units: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed (Debian: apt-get install systemd; scripts/bootstrap.sh)")
    units = sorted(rendered_units.iterdir())
    assert {unit.name for unit in units} == {f"sanav-{n}.service" for n in (*NODES, "router", "can")} | {
        "sanav.target"
    }
    result = subprocess.run(
        [analyze, "verify", "--man=no", *map(str, units)],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=rendered_units,
    )
    # verify exits 0 on unknown keys or values it ignores; its warnings count as failures here.
    assert result.returncode == 0 and not result.stderr.strip() and not result.stdout.strip(), result.stderr
    broken = rendered_units.parent / "sanav-broken.service"
    broken.write_text(
        (rendered_units / "sanav-safety.service").read_text().replace("WatchdogSec=", "WatchdogSek=")
    )
    check = subprocess.run(
        [analyze, "verify", "--man=no", str(broken)], capture_output=True, text=True, timeout=30
    )
    assert "WatchdogSek" in check.stderr, "verify must flag an unknown key (else this test checks nothing)"


def test_node_units_share_the_service_contract() -> None:
    profile = load_profile("real")
    for node in NODES:
        unit = node_unit(node)
        assert node in NODE_FACTORIES
        assert one(unit, "Service", "Type") == "notify" and one(unit, "Service", "NotifyAccess") == "main"
        assert (
            one(unit, "Service", "ExecStart")
            == f"{PREFIX}/venv/bin/sanav node {node} --profile ${{SANAV_PROFILE}}"
        )
        assert one(unit, "Service", "Restart") == "on-failure"
        assert (
            int(one(unit, "Unit", "StartLimitBurst")) >= 3
            and timespan_s(one(unit, "Unit", "StartLimitIntervalSec")) > 0
        )
        assert one(unit, "Service", "StandardOutput") == "journal" == one(unit, "Service", "StandardError")
        assert one(unit, "Service", "User") == "sanav" and one(unit, "Install", "WantedBy") == "sanav.target"
        assert one(unit, "Unit", "PartOf") == "sanav.target"
        env = unit_environment(unit)
        assert env["SANAV_PROFILE"] == "/etc/sanav/profile.toml" and env["SANAV_NODE"] == node
        assert env["SANAV_ZENOH_CONFIG"] == f"/etc/sanav/zenoh/{node}.json5"
        assert env["PYTHONFAULTHANDLER"] == "1"
        watchdog_s = timespan_s(one(unit, "Service", "WatchdogSec"))
        if node in RATE_KEYS:  # the loop pings every half WatchdogSec: leave room for many loop periods
            period_s = 1.0 / getattr(profile.rates, RATE_KEYS[node])
            assert watchdog_s / 2 >= 5 * period_s, (node, watchdog_s, period_s)
    base = node_unit("base")
    assert (
        one(base, "Service", "ExecStopPost") == f"{PREFIX}/venv/bin/python {PREFIX}/bin/sanav-zero-velocity"
    )
    for node in ("base", "ultrasonic"):
        assert "sanav-can.service" in node_unit(node)["Unit"]["Requires"]
    router = parse_unit(UNITS / "sanav-router.service")
    assert one(router, "Service", "Type") == "notify"
    assert timespan_s(one(router, "Service", "WatchdogSec")) > 0
    assert one(router, "Service", "ExecStart").split() == [
        f"{PREFIX}/venv/bin/python", f"{PREFIX}/bin/sanav-router", "--config", "${SANAV_ROUTER_CONFIG}",
        "--listen", "${SANAV_ROUTER_LISTEN}", "--tls-dir", "${SANAV_TLS_DIR}",
    ]  # fmt: skip
    site = env_file(DEPLOY / "sanav.env")
    assert site["SANAV_ROUTER_CONFIG"] == "/etc/sanav/zenoh/router.json5"
    assert site["SANAV_TLS_DIR"] == "/etc/sanav/tls"


def test_units_start_in_order_router_drivers_safety_policy_dashboard() -> None:
    after: dict[str, set[str]] = {}
    for unit_path in UNITS.glob("*.service"):
        unit = parse_unit(unit_path)
        after[unit_path.name] = {name for line in unit["Unit"].get("After", []) for name in line.split()}
        for line in unit["Unit"].get("Before", []):
            for name in line.split():
                after.setdefault(name, set()).add(unit_path.name)

    def starts_after(unit: str, other: str, seen: frozenset[str] = frozenset()) -> bool:
        direct = after.get(unit, set())
        return other in direct or any(starts_after(u, other, seen | {unit}) for u in direct - seen)

    chain = [
        ["sanav-router.service"],
        [f"sanav-{d}.service" for d in DRIVERS],
        ["sanav-safety.service"],
        ["sanav-policy.service"],
        ["sanav-dashboard.service"],
    ]
    for earlier, later in zip(chain, chain[1:], strict=False):
        for a in earlier:
            for b in later:
                assert starts_after(b, a), f"{b} must start after {a}"
                assert not starts_after(a, b), f"ordering cycle between {a} and {b}"
    for driver in ("base", "ultrasonic"):
        assert starts_after(f"sanav-{driver}.service", "sanav-can.service")


# --- the notify path with a unit's settings -----------------------------------------------------------------


@pytest.fixture
def notify_socket() -> Iterator[NotifySocket]:
    server = NotifySocket()
    yield server
    server.close()


def test_node_with_the_units_settings_notifies_ready_then_watchdog_until_its_loop_hangs(
    tmp_path: Path, notify_socket: NotifySocket
) -> None:
    unit = node_unit("safety")
    watchdog_s = timespan_s(one(unit, "Service", "WatchdogSec"))
    rate_hz = load_profile("real").rates.safety_hz
    hang_after_s = 3.6 * watchdog_s / 2  # pings at 0, T/2, T, 3T/2 and then the loop hangs
    env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_USEC", "WATCHDOG_PID", "NOTIFY_SOCKET")}
    env.update(unit_environment(unit))
    # The safety node's TLS client config lives on the robot; this node uses a plain loopback router.
    env.pop("SANAV_ZENOH_CONFIG")
    env["NOTIFY_SOCKET"] = notify_socket.path
    env["WATCHDOG_USEC"] = str(round(watchdog_s * 1e6))  # what systemd sets from WatchdogSec
    command = one(unit, "Service", "ExecStart").split()
    assert command[:3] == [f"{PREFIX}/venv/bin/sanav", "node", "safety"]
    with router_in_process() as router:
        profile = tmp_path / "profile.toml"
        profile.write_text(
            f'name = "deploytest"\nrobot = "{ROBOT}"\n[zenoh]\nrouter = "{router}"\n'
            f"[rates]\nidle_hz = {rate_hz}\n[timeouts]\nconnect_s = 5.0\n"
            f"[nodes.idle]\nhang_after_ticks = {round(hang_after_s * rate_hz)}\n"
        )
        command = [str(VENV / "bin" / "sanav"), "node", "idle", "--profile", str(profile)]
        node = subprocess.Popen(command, env=env, cwd=tmp_path, stderr=subprocess.PIPE)
        try:
            assert wait_until(lambda: bool(notify_socket.times("READY=1")) or node.poll() is not None, 20.0)
            assert node.poll() is None, node.stderr.read().decode()
            ready = notify_socket.times("READY=1")[0]
            # the hang, then a full WatchdogSec of silence (systemd would have killed the node by then)
            assert wait_until(
                lambda: (
                    time.monotonic() - max(notify_socket.times("WATCHDOG=1"), default=ready)
                    > watchdog_s * 1.1
                ),
                hang_after_s + 3 * watchdog_s,
            )
            assert node.poll() is None, "the loop hangs; the process is still there"
            node.send_signal(signal.SIGABRT)  # systemd's WatchdogSignal= default
            _, stderr = node.communicate(timeout=10)
        finally:
            if node.poll() is None:
                node.kill()
                node.wait()
    assert node.returncode == -signal.SIGABRT
    # PYTHONFAULTHANDLER=1 from the unit: the journal gets the stack of the hung loop
    assert b"Fatal Python error: Aborted" in stderr and b"in step" in stderr, stderr.decode()[-2000:]
    states = [line for _, line in notify_socket.messages]
    assert states.count("READY=1") == 1 and "STOPPING=1" not in states, states
    pings = notify_socket.times("WATCHDOG=1")
    assert len(pings) >= 3, pings
    assert pings[0] - ready < watchdog_s / 2, "the first ping comes with the first tick"
    assert pings[-1] - ready < hang_after_s + 0.3, "the last ping comes before the hang"
    intervals = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    assert all(0.9 * watchdog_s / 2 <= gap <= 1.25 * watchdog_s / 2 for gap in intervals), (
        watchdog_s,
        intervals,
    )


# --- TLS and access control of the router -------------------------------------------------------------------


def make_certs(folder: Path, *names: str) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed (Debian: apt-get install openssl)")
    subprocess.run(
        [str(DEPLOY / "bin" / "sanav-make-certs"), str(folder), *names],
        check=True,
        timeout=60,
        capture_output=True,
    )


def client_config(folder: Path, node: str, router: str, tls_dir: Path) -> zenoh.Config:
    text = (DEPLOY / "zenoh" / "client.json5.in").read_text()
    text = text.replace("@NODE@", node).replace("@TLS_DIR@", str(tls_dir)).replace("@ROUTER@", router)
    path = folder / f"{node}-{tls_dir.name}.json5"
    path.write_text(text)
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("connect/timeout_ms", "5000")
    return config


class TlsRouter:
    """deploy/bin/sanav-router in a child process, up once it has sent READY=1; its log goes to a file."""

    def __init__(self, config: Path, tls_dir: Path, notify: NotifySocket, log_path: Path):
        self.endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_USEC", "WATCHDOG_PID")}
        env.update(NOTIFY_SOCKET=notify.path, WATCHDOG_USEC="2000000")
        self.notify = notify
        self.log_path = log_path
        command = [sys.executable, str(DEPLOY / "bin" / "sanav-router"), "--config", str(config),
                   "--listen", self.endpoint, "--tls-dir", str(tls_dir)]  # fmt: skip
        with log_path.open("wb") as log:
            self.process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)

    def __enter__(self) -> TlsRouter:
        up = wait_until(lambda: bool(self.notify.times("READY=1")) or self.process.poll() is not None, 20.0)
        if self.process.poll() is not None or not up:
            self.__exit__()
            pytest.fail(f"sanav-router did not start: {self.log_path.read_text()}")
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


Received = dict[str, dict[str, dict[str, int]]]
"""listener -> topic -> sender -> samples received."""


def deliveries(
    router: TlsRouter,
    folder: Path,
    tls_dir: Path,
    senders: tuple[str, ...],
    listeners: tuple[str, ...] = ("base",),
    count: int = 20,
) -> Received:
    """Each sender puts `count` samples on cmd/safe and on cmd/policy; what each listener received."""
    topics = ("cmd/safe", "cmd/policy")
    received: Received = {listener: {topic: {} for topic in topics} for listener in listeners}
    lock = threading.Lock()

    def counter(listener: str):
        def on_sample(sample: zenoh.Sample) -> None:
            topic = "cmd/safe" if str(sample.key_expr).endswith("cmd/safe") else "cmd/policy"
            sender = bytes(sample.payload).decode().split(":")[0]
            with lock:
                by_sender = received[listener][topic]
                by_sender[sender] = by_sender.get(sender, 0) + 1

        return on_sample

    sessions = []
    try:
        for listener in listeners:
            sessions.append(zenoh.open(client_config(folder, listener, router.endpoint, tls_dir)))
            sessions[-1].declare_subscriber(f"sanav/{ROBOT}/cmd/**", counter(listener))
        publishers = {}
        for sender in senders:
            sessions.append(zenoh.open(client_config(folder, sender, router.endpoint, tls_dir)))
            publishers[sender] = {t: sessions[-1].declare_publisher(f"sanav/{ROBOT}/{t}") for t in topics}
        assert wait_until(lambda: bool(publishers["safety"]["cmd/safe"].matching_status.matching), 5.0)
        time.sleep(0.2)  # every listener's subscription has reached the router
        for sender in sorted(senders, key=lambda s: s == "safety"):  # the safety node last
            for k in range(count):
                for publisher in publishers[sender].values():
                    publisher.put(f"{sender}:{k}".encode())
        wait_until(lambda: all(r["cmd/safe"].get("safety", 0) >= count for r in received.values()), 5.0)
        time.sleep(0.3)  # anything let through would have arrived by now (it was sent before the safety's)
    finally:
        for session in sessions:
            session.close()
    return received


def test_router_acl_delivers_only_the_safety_nodes_commands(
    tmp_path: Path, notify_socket: NotifySocket
) -> None:
    tls = tmp_path / "tls"
    make_certs(tls, "router", "safety", "base", "policy", "dashboard", "intruder")
    senders = ("safety", "policy", "dashboard", "intruder")
    router_json5 = DEPLOY / "zenoh" / "router.json5"
    with TlsRouter(router_json5, tls, notify_socket, tmp_path / "router.log") as router:
        received = deliveries(router, tmp_path, tls, senders, listeners=("base", "dashboard"))
        assert router.process.poll() is None
        # A certificate from another CA (the client trusts the router; the router does not trust it),
        # and no client certificate at all: the router refuses the TLS handshake.
        rogue = tmp_path / "rogue"
        make_certs(rogue, "safety")
        rogue_config = client_config(tmp_path, "safety", router.endpoint, rogue)
        rogue_config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls / "ca.pem")))
        anonymous = client_config(tmp_path, "safety", router.endpoint, tls)
        anonymous.insert_json5("transport/link/tls/connect_certificate", "null")
        anonymous.insert_json5("transport/link/tls/connect_private_key", "null")
        for config in (rogue_config, anonymous):
            config.insert_json5("connect/timeout_ms", "1500")
            with pytest.raises(zenoh.ZError):
                zenoh.open(config).close()
    for listener in ("base", "dashboard"):  # the dashboard may subscribe, and sees what the base sees
        assert received[listener]["cmd/safe"] == {"safety": 20}, received  # policy, dashboard, intruder: 0
        # the policy still publishes its proposal; the dashboard and an unknown name publish nothing
        assert received[listener]["cmd/policy"] == {"policy": 20}, received
    assert notify_socket.times("WATCHDOG=1"), "the router pings the watchdog while it routes"


def test_without_access_control_the_same_test_sees_the_intruder(
    tmp_path: Path, notify_socket: NotifySocket
) -> None:
    """The control: with access_control off, the intruder's and the dashboard's commands reach the base."""
    tls = tmp_path / "tls"
    make_certs(tls, "router", "safety", "base", "dashboard", "intruder")
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    config.insert_json5("access_control/enabled", "false")
    open_config = tmp_path / "router-open.json5"
    open_config.write_text(str(config))
    with TlsRouter(open_config, tls, notify_socket, tmp_path / "router.log") as router:
        received = deliveries(router, tmp_path, tls, ("safety", "dashboard", "intruder"))
    assert received["base"]["cmd/safe"] == {"safety": 20, "dashboard": 20, "intruder": 20}, received


def acl_allows(acl: dict, subject: str, message: str, flow: str, key: str) -> bool:
    """Whether the ACL allows `message` on `key` for a subject id (no deny rules in ours: allow wins)."""
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert all(rule["permission"] == "allow" for rule in rules.values())
    granted = [
        rules[r] for policy in acl["policies"] if subject in policy["subjects"] for r in policy["rules"]
    ]
    return any(
        message in rule["messages"]
        and flow in rule.get("flows", ["ingress", "egress"])
        and any(zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)) for pattern in rule["key_exprs"])
        for rule in granted
    )


def test_acl_covers_every_topic_and_gives_cmd_safe_to_the_safety_node_alone() -> None:
    acl = json.loads(
        zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5")).get_json("access_control")
    )
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {subject["id"]: subject["cert_common_names"] for subject in acl["subjects"]}
    assert subjects == {node: [node] for node in NODES}, "one subject per node, matched by certificate name"
    for topic in TOPICS:
        key = topic.key(ROBOT, "x") if topic.per_node else topic.key(ROBOT)
        publishers = {
            node
            for node in NODES
            if acl_allows(acl, node, "put", "ingress", topic.key(ROBOT, node) if topic.per_node else key)
        }
        if topic is CMD_SAFE:
            assert publishers == {"safety"}
        elif topic is HEARTBEAT:
            assert publishers == set(ROBOT_NODES)
            assert not acl_allows(acl, "policy", "put", "ingress", HEARTBEAT.key(ROBOT, "safety")), (
                "no spoofing"
            )
        elif topic.suffix in SIM_ONLY:
            assert not publishers, (topic.suffix, publishers)
        else:
            assert len(publishers) == 1 and publishers <= set(ROBOT_NODES), (topic.suffix, publishers)
        for node in NODES:
            assert acl_allows(acl, node, "declare_subscriber", "ingress", key), (node, topic.suffix)
            assert acl_allows(acl, node, "put", "egress", key), (node, topic.suffix)
    for node in ROBOT_NODES:
        assert acl_allows(acl, node, "liveliness_token", "ingress", liveliness_key(ROBOT, node))
    assert not any(
        acl_allows(acl, "dashboard", message, "ingress", f"sanav/{ROBOT}/cmd/safe")
        for message in ("put", "delete", "liveliness_token", "declare_queryable", "query")
    )


# --- zero velocity on the base's stop -----------------------------------------------------------------------


def load_script(name: str):
    loader = importlib.machinery.SourceFileLoader(name.replace("-", "_"), str(DEPLOY / "bin" / name))
    spec = importlib.util.spec_from_loader(loader.name, loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def test_zero_velocity_sends_checksummed_zero_wheel_commands_with_fresh_counters() -> None:
    zero = load_script("sanav-zero-velocity")
    channel = f"zero-{os.getpid()}"
    with (
        can.Bus(interface="virtual", channel=channel) as sender,
        can.Bus(interface="virtual", channel=channel) as bus,
    ):
        sleeps: list[float] = []
        assert zero.send_zero_velocity(sender, 5, first_counter=14, sleep=sleeps.append) == 5
        frames = [bus.recv(1.0) for _ in range(5)]
        assert bus.recv(0.05) is None
    decoded = [decode_message(frame, {WHEEL_CMD}) for frame in frames]
    assert all(isinstance(d, DecodedFrame) for d in decoded), decoded  # checksum, length, ranges all pass
    assert all(d.signals["LeftWheelSpeed"] == 0.0 == d.signals["RightWheelSpeed"] for d in decoded)
    assert [d.signals["Counter"] for d in decoded] == [14, 15, 0, 1, 2]
    assert sleeps == [zero.CYCLE_S] * 4
    with pytest.raises(ValueError):
        zero.zero_frames(16)


def test_zero_velocity_command_line_as_the_unit_runs_it() -> None:
    command = one(node_unit("base"), "Service", "ExecStopPost").split()
    command = [
        sys.executable
        if c == f"{PREFIX}/venv/bin/python"
        else c.replace(f"{PREFIX}/bin", str(DEPLOY / "bin"))
        for c in command
    ]
    ok = subprocess.run(
        [*command, "--interface", "virtual", "--channel", "zero-cli"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert ok.returncode == 0 and "sent 5 zero WHEEL_CMD frames" in ok.stdout, ok.stderr
    missing = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, "SANAV_CAN_CHANNEL": "sanavnocan9"},
    )
    assert missing.returncode == 1 and "sanavnocan9" in missing.stderr, (
        "an unusable bus must fail the command"
    )


# --- install.sh ---------------------------------------------------------------------------------------------


def tree(root: Path) -> dict[str, tuple[str, int]]:
    return {
        str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), stat.S_IMODE(p.stat().st_mode))
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def install(*args: str) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), *args], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    return result


def test_install_twice_is_harmless_and_uninstall_removes_it_all(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed (Debian: apt-get install openssl)")
    root = tmp_path / "root"
    install("--root", str(root), "--skip-python")
    first = tree(root)
    for unit in UNITS.iterdir():
        assert (root / "etc/systemd/system" / unit.name).read_bytes() == unit.read_bytes()
    assert (root / "etc/udev/rules.d/99-sanav-realsense.rules").is_file()
    assert {f"etc/sanav/tls/{n}.key" for n in (*NODES, "router", "ca")} <= set(first)
    assert first["etc/sanav/tls/safety.key"][1] == 0o640 and first["etc/sanav/tls/ca.key"][1] == 0o600
    assert first["opt/sanav/bin/sanav-zero-velocity"][1] == 0o755
    safety = json.loads(
        zenoh.Config.from_file(str(root / "etc/sanav/zenoh/safety.json5")).get_json("transport/link/tls")
    )
    assert safety["connect_certificate"] == "/etc/sanav/tls/safety.pem" and safety["enable_mtls"]
    assert (root / "etc/sanav/profile.toml").read_text() == (REPO / "robot/profiles/real.toml").read_text()

    install("--root", str(root), "--skip-python")
    assert tree(root) == first, "a second run changes nothing"
    site_env = root / "etc/sanav/sanav.env"
    site_env.write_text(site_env.read_text() + "SANAV_CAN_CHANNEL=can1\n")
    again = install("--root", str(root), "--skip-python")
    assert "SANAV_CAN_CHANNEL=can1" in site_env.read_text() and "kept your" in again.stderr

    install("--root", str(root), "--uninstall")
    assert not [p for p in root.rglob("*") if not p.is_dir()], "uninstall leaves no file behind"
    install("--root", str(root), "--uninstall")  # and undoing twice is harmless too


def test_shell_scripts_parse() -> None:
    for script in (
        DEPLOY / "install.sh",
        DEPLOY / "bin" / "sanav-make-certs",
        DEPLOY / "bin" / "sanav-can-up",
    ):
        assert subprocess.run(["bash", "-n", str(script)], capture_output=True, timeout=10).returncode == 0, (
            script
        )


def test_nodes_reach_the_tls_router_through_their_deployed_client_config(
    tmp_path: Path, notify_socket: NotifySocket, monkeypatch: pytest.MonkeyPatch
) -> None:
    from robot.session import ZENOH_CONFIG_ENV, open_client

    tls = tmp_path / "tls"
    make_certs(tls, "router", "safety", "base")
    with TlsRouter(DEPLOY / "zenoh" / "router.json5", tls, notify_socket, tmp_path / "router.log") as router:
        got: list[bytes] = []
        listener = zenoh.open(client_config(tmp_path, "base", router.endpoint, tls))
        listener.declare_subscriber(f"sanav/{ROBOT}/cmd/safe", lambda sample: got.append(bytes(sample.payload)))
        text = (DEPLOY / "zenoh" / "client.json5.in").read_text()
        text = text.replace("@NODE@", "safety").replace("@TLS_DIR@", str(tls)).replace("@ROUTER@", router.endpoint)
        deployed = tmp_path / "safety.json5"
        deployed.write_text(text)
        monkeypatch.setenv(ZENOH_CONFIG_ENV, str(deployed))
        session = open_client(connect_timeout_s=5.0)  # the loopback tcp default would not reach a TLS router
        try:
            publisher = session.declare_publisher(f"sanav/{ROBOT}/cmd/safe")
            wait_until(lambda: bool(publisher.matching_status.matching), 5.0)
            for _ in range(5):
                publisher.put(b"zero")
            assert wait_until(lambda: len(got) == 5, 5.0), got
        finally:
            session.close()
            listener.close()
