"""`sanav bench policy`: TD3 updates/s, decision latency, and the paper CNN's forward time.

Each measure is repeated `runs` times and the median reported (the machine is shared and noisy).
"""

from __future__ import annotations

import statistics
import time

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


def bench_policy(runs: int = 5, num_threads: int = 2) -> dict:
    """Median of `runs` runs of each measure, with every run's value."""
    updates = {128: [], 256: []}
    p50, p99 = [], []
    for _ in range(runs):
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
        "paper_cnn_forward_ms (720x1280)": {"median": statistics.median(paper), "runs": paper},
        "paper_cnn_parameters": count_parameters(PaperDepthCnn()),
    }
    return result
