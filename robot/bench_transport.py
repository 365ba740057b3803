"""Camera transport benchmark: D435-sized colour + depth at 30 Hz between two processes through the router.

Three processes, as on the robot: a router (`python -m robot.session`), a publisher (this module with
`--publish`) standing in for the camera driver, and the subscriber (the caller of
`bench_camera_transport`). Latency runs from the frame's source timestamp (`stamp_ns`, taken when the
publisher "captures" the frame, before encoding) to the subscriber's callback, and to the end of decoding
(the message validated and its array ready); both processes read the same host clock.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH_ROBOT = "bench"


def _percentiles_ms(values_ns: list[int]) -> dict[str, float | None]:
    if not values_ns:
        return {"p50": None, "p99": None, "max": None, "mean": None}
    data = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {
        "p50": round(float(np.percentile(data, 50)), 3),
        "p99": round(float(np.percentile(data, 99)), 3),
        "max": round(float(data.max()), 3),
        "mean": round(float(data.mean()), 3),
    }


def _publish(router: str, seconds: float, warmup_s: float, rate_hz: float, width: int, height: int) -> dict[str, Any]:
    """The camera side: publish colour then depth every tick on a deadline schedule; returns its stats."""
    from robot.messages import Image
    from robot.runtime import RateSchedule
    from robot.session import TypedPublisher, open_client
    from robot.topics import CAMERA_COLOR, CAMERA_DEPTH

    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = rng.integers(0, 10_000, (height, width), dtype=np.uint16)
    session = open_client(router, connect_timeout_s=10.0)
    color_pub = TypedPublisher(session, CAMERA_COLOR, BENCH_ROBOT)
    depth_pub = TypedPublisher(session, CAMERA_DEPTH, BENCH_ROBOT)
    if not (color_pub.wait_for_subscribers(10.0) and depth_pub.wait_for_subscribers(10.0)):
        raise RuntimeError("no subscriber appeared")
    schedule = RateSchedule(1.0 / rate_hz, time.monotonic())
    end = time.monotonic() + warmup_s + seconds
    put_ns: list[int] = []
    while time.monotonic() < end:
        time.sleep(schedule.wait_s(time.monotonic()))
        schedule.tick(time.monotonic())
        for publisher, array, encoding in ((color_pub, color, "rgb8"), (depth_pub, depth, "z16")):
            array.flat[0] = schedule.ticks % 200  # a per-frame mark the subscriber checks
            started = time.time_ns()
            publisher.put(Image.from_array(array, encoding, stamp_ns=started, frame_id="camera_color_optical"
                                           if encoding == "rgb8" else "camera_depth_optical"))
            put_ns.append(time.time_ns() - started)
    time.sleep(0.2)
    session.close()
    return {"frames": schedule.ticks, "overruns": schedule.overruns, "encode_put_ms": _percentiles_ms(put_ns)}


def bench_camera_transport(
    seconds: float = 5.0,
    *,
    rate_hz: float = 30.0,
    width: int = 848,
    height: int = 480,
    warmup_s: float = 0.5,
    router: str | None = None,
) -> dict[str, Any]:
    """Colour (rgb8) and depth (z16) frames at `rate_hz` from a child process to a subscriber here.

    `router`: an endpoint of a running router; None starts one in its own process on a free port.
    Returns per stream: frames sent and received, delivered rate, and latency percentiles in ms from the
    source timestamp to the callback and to the decoded array (frames of the warm-up are left out).
    """
    from robot.messages import Decoder, Image
    from robot.session import RouterProcess, open_client
    from robot.topics import CAMERA_COLOR, CAMERA_DEPTH

    router_process = None if router is not None else RouterProcess().start()
    endpoint = router if router is not None else router_process.endpoint
    warmup_frames = round(warmup_s * rate_hz)
    streams: dict[str, dict[str, Any]] = {}
    lock = threading.Lock()
    session = open_client(endpoint, connect_timeout_s=10.0)
    subscribers = []
    try:
        for label, topic in (("color", CAMERA_COLOR), ("depth", CAMERA_DEPTH)):
            record: dict[str, Any] = {
                "received": 0, "callback_ns": [], "decoded_ns": [], "first_ns": None, "last_ns": None,
                "bad_frames": 0, "bytes": 0, "decoder": Decoder(Image, source=label),
            }
            streams[label] = record

            def on_sample(sample: Any, record: dict[str, Any] = record) -> None:
                arrived = time.time_ns()
                payload = sample.payload
                image = record["decoder"](payload)
                decoded = time.time_ns()
                if image is None:
                    return
                pixels = image.array()
                with lock:
                    if pixels.flat[0] != image.seq % 200 or pixels.shape[:2] != (height, width):
                        record["bad_frames"] += 1
                    if image.seq <= warmup_frames:
                        return
                    record["received"] += 1
                    record["bytes"] = len(payload)
                    record["callback_ns"].append(arrived - image.stamp_ns)
                    record["decoded_ns"].append(decoded - image.stamp_ns)
                    record["first_ns"] = record["first_ns"] or arrived
                    record["last_ns"] = arrived

            subscribers.append(session.declare_subscriber(topic.key(BENCH_ROBOT), on_sample))

        repo_root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [repo_root, env.get("PYTHONPATH")]))
        publisher = subprocess.run(
            [sys.executable, "-m", "robot.bench_transport", "--publish", "--router", endpoint,
             "--seconds", str(seconds), "--warmup", str(warmup_s), "--rate", str(rate_hz),
             "--width", str(width), "--height", str(height)],
            env=env, cwd=repo_root, capture_output=True, text=True, timeout=seconds + warmup_s + 60,
        )
        if publisher.returncode != 0:
            raise RuntimeError(f"publisher failed ({publisher.returncode}): {publisher.stderr[-2000:]}")
        publisher_stats = json.loads(publisher.stdout.strip().splitlines()[-1])
        time.sleep(0.3)  # drain
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
        session.close()
        if router_process is not None:
            router_process.stop()

    sent = publisher_stats["frames"] - warmup_frames
    result: dict[str, Any] = {
        "seconds": seconds,
        "rate_hz": rate_hz,
        "resolution": f"{width}x{height}",
        "router": "own process" if router is None else endpoint,
        "publisher": publisher_stats,
    }
    with lock:
        for label, record in streams.items():
            span_s = ((record["last_ns"] or 0) - (record["first_ns"] or 0)) / 1e9
            received = record["received"]
            result[label] = {
                "encoding": "rgb8" if label == "color" else "z16",
                "payload_bytes": record["bytes"],
                "sent": sent,
                "received": received,
                "delivered_fraction": round(received / sent, 4) if sent > 0 else None,
                "delivered_hz": round((received - 1) / span_s, 2) if received > 1 and span_s > 0 else None,
                "latency_to_callback_ms": _percentiles_ms(record["callback_ns"]),
                "latency_to_decoded_ms": _percentiles_ms(record["decoded_ns"]),
                "bad_frames": record["bad_frames"],
                "rejected": dict(record["decoder"].rejected),
            }
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="sanav camera transport benchmark")
    parser.add_argument("--publish", action="store_true", help="run the publisher side (internal)")
    parser.add_argument("--router", default=None)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--warmup", type=float, default=0.5)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--width", type=int, default=848)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args(argv)
    if args.publish:
        stats = _publish(args.router, args.seconds, args.warmup, args.rate, args.width, args.height)
        print(json.dumps(stats))
        return 0
    result = bench_camera_transport(args.seconds, rate_hz=args.rate, width=args.width, height=args.height,
                                    warmup_s=args.warmup, router=args.router)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
