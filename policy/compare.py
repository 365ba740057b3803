"""Paired comparison of two evaluations on the same episodes (`sanav compare A B`).

Why: two controllers evaluated with one seed meet exactly the same layouts and crowd motions (episode i
uses seed + i, `policy.evaluation`), so their outcomes pair up episode by episode. The Wilson intervals of
each rate ignore that pairing and are about twice as wide as the question "is B better than A on these
episodes?" needs. The exact McNemar test asks it directly: of the episodes where exactly one of the two
succeeded, is the split further from even than chance would make it? Only the discordant episodes count;
the ones both pass or both fail say nothing about which is better.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safety.rules import Outcome


class CompareError(ValueError):
    """Two evaluations that cannot be paired, or a file that is not an evaluation summary."""


@dataclass(frozen=True)
class PairedResult:
    scenario: str
    episodes: int
    a_success: float
    b_success: float
    a_only: int
    """Episodes A got through and B did not."""
    b_only: int
    p_value: float
    """Exact two-sided McNemar (binomial on the discordant episodes, p = 1/2)."""


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value: twice the smaller binomial tail of the discordant split, at most 1."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired(a: dict[str, Any], b: dict[str, Any]) -> PairedResult:
    """Compare two `summarise` dicts episode by episode; refuses two that did not run the same episodes."""
    for name, summary in (("A", a), ("B", b)):
        if not isinstance(summary.get("outcomes"), list):
            raise CompareError(f"{name} has no per-episode 'outcomes' (written by an older sanav eval?)")
    for key in ("scenario", "seed", "episodes"):
        if a.get(key) != b.get(key):
            raise CompareError(f"not the same episodes: {key} is {a.get(key)!r} in A and {b.get(key)!r} in B")
    if len(a["outcomes"]) != len(b["outcomes"]):
        raise CompareError(f"A has {len(a['outcomes'])} outcomes and B {len(b['outcomes'])}")
    a_pass = [o == Outcome.SUCCESS.value for o in a["outcomes"]]
    b_pass = [o == Outcome.SUCCESS.value for o in b["outcomes"]]
    n = len(a_pass)
    a_only = sum(x and not y for x, y in zip(a_pass, b_pass, strict=True))
    b_only = sum(y and not x for x, y in zip(a_pass, b_pass, strict=True))
    return PairedResult(str(a["scenario"]), n, sum(a_pass) / n if n else 0.0, sum(b_pass) / n if n else 0.0,
                        a_only, b_only, mcnemar_exact(a_only, b_only))


def load_summary(path: Path) -> dict[str, Any]:
    """An evaluation JSON (`sanav eval --json`, `sanav eval-all --out`), with a clear error for anything else."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CompareError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CompareError(f"{path}: not an evaluation JSON ({exc})") from None
    if not isinstance(data, dict) or "scenario" not in data:
        raise CompareError(f"{path}: not an evaluation summary (no 'scenario')")
    return data


def compare_paths(a: Path, b: Path) -> list[PairedResult]:
    """Two JSON files, or two folders of them (`sanav eval-all --out`), paired scenario by scenario."""
    if a.is_dir() != b.is_dir():
        raise CompareError("give two JSON files or two folders, not one of each")
    if not a.is_dir():
        return [paired(load_summary(a), load_summary(b))]
    names = sorted({p.name for p in a.glob("*.json")} & {p.name for p in b.glob("*.json")})
    if not names:
        raise CompareError(f"{a} and {b} have no scenario JSON in common")
    return [paired(load_summary(a / name), load_summary(b / name)) for name in names]
