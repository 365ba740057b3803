"""`sanav bench policy`: TD3 updates/s, decision latency, and the paper CNN's forward time.

Each measure is repeated `runs` times and the median reported (the machine is shared and noisy).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from policy.cnn import PaperDepthCnn, count_parameters
from policy.td3 import bench_act_latency, bench_td3_updates


def _paper_cnn_forward_ms(repeats: int = 3) -> float:
    cnn = PaperDepthCnn().eval()
    frame = torch.rand(1, 1, 720, 1280)
    with torch.inference_mode():
        cnn(frame)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            cnn(frame)
            times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def service_decision_ms(calls: int = 40, period_s: float = 0.1) -> dict[str, dict[str, float]]:
    """Median ms of one decision of the shipped policy as the policy service runs it (one thread), per backend,
    back-to-back and paced at the control rate: the second is what the stack pays (cold caches)."""
    from policy.service import SHIPPED_POLICY, load_runner
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="dynamic8")
    obs, _ = env.reset(seed=0)
    for _ in range(10):  # a history with some rows filled
        obs, *_ = env.step(np.array([0.3, 0.2], np.float32))
    result = {}
    for inference in ("onnxruntime", "torch"):
        runner = load_runner(str(SHIPPED_POLICY), inference=inference)
        for _ in range(10):
            runner.act(obs)
        for mode, pause in (("back_to_back", 0.0), ("paced", period_s)):
            times = []
            for _ in range(calls):
                if pause:
                    time.sleep(pause)
                start = time.perf_counter()
                runner.act(obs)
                times.append(1e3 * (time.perf_counter() - start))
            result[f"{inference} {mode}"] = statistics.median(times)
    env.close()
    return result


def bench_policy(runs: int = 5, num_threads: int = 2) -> dict:
    """Median of `runs` runs of each measure, with every run's value."""
    updates = {128: [], 256: []}
    p50, p99 = [], []
    service: dict[str, list[float]] = {}
    for _ in range(runs):
        for key, value in service_decision_ms().items():
            service.setdefault(key, []).append(value)
        for batch in updates:
            updates[batch].append(bench_td3_updates(batch_size=batch, n_updates=40, num_threads=num_threads)["updates_per_s_median"])
        latency = bench_act_latency(n_calls=200, num_threads=num_threads)
        p50.append(latency["p50_ms"])
        p99.append(latency["p99_ms"])
    torch.set_num_threads(num_threads)
    paper = [_paper_cnn_forward_ms() for _ in range(max(1, runs // 2))]
    result = {
        "num_threads": num_threads,
        "td3_updates_per_s (batch 128)": {"median": statistics.median(updates[128]), "runs": updates[128]},
        "td3_updates_per_s (batch 256)": {"median": statistics.median(updates[256]), "runs": updates[256]},
        "act_latency_p50_ms": {"median": statistics.median(p50), "runs": p50},
        "act_latency_p99_ms": {"median": statistics.median(p99), "runs": p99},
        **{f"service decision ms, shipped policy, 1 thread: {key}": {"median": statistics.median(values),
                                                                      "runs": values}
           for key, values in service.items()},
        "paper_cnn_forward_ms (720x1280)": {"median": statistics.median(paper), "runs": paper},
        "paper_cnn_parameters": count_parameters(PaperDepthCnn()),
    }
    return result
