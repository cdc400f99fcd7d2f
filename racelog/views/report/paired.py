"""Paired comparisons of two agents on the same episodes (common random numbers).

Every agent of an evaluation run meets the same initial states and the same noise in
episode k of a setting, so two agents' outcomes pair up episode by episode. McNemar's
exact test asks whether the episodes only one of them brings to the goal split evenly:
a sharper question than whether two 95% intervals overlap.
"""

from __future__ import annotations

import math
from pathlib import Path

from racelog.store.queries import run_query


def mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the binomial test of min(b, c) out of b + c at 1/2."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    log_half = n * math.log(0.5)
    terms = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in range(k + 1)]
    top = max(terms)
    tail = math.exp(top + log_half) * sum(math.exp(t - top) for t in terms)
    return min(1.0, 2.0 * tail)


def paired_goals(root: Path, eval_run: str, a: str, b: str) -> list[dict]:
    """Per setting: episodes where only `a`, only `b`, both or neither reached the goal,
    and McNemar's p-value of the difference."""
    cols, rows = run_query("_paired_goals", root, [eval_run], variables={"a": a, "b": b})
    out = []
    for row in rows:
        r = dict(zip(cols, row, strict=True))
        r["a"], r["b"] = a, b
        r["p_value"] = mcnemar(int(r["only_a"]), int(r["only_b"]))
        out.append(r)
    return out
