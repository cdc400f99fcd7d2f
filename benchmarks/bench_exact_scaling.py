"""Exact evaluation against the number of states: the oracle's build and the expert's
exact figures in all six settings, per map, each map in a fresh process (its peak RSS
is its own). Maps: the shipped ones given, and open N x N maps (start line at the
bottom, goal line at the top: the densest closures for their size).

    .venv/bin/python benchmarks/bench_exact_scaling.py
    .venv/bin/python benchmarks/bench_exact_scaling.py --maps barto-big --open 50,80,120
    PYTHONPATH=TREE .venv/bin/python -P benchmarks/bench_exact_scaling.py   # another tree

Columns: states (the oracle's), bound (racelog.model.limits.closure_bound, the limit
checked before building), CPU seconds of the build and of the exact figures, peak RSS,
and bytes a state at the peak.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ONE = """
import json, resource, sys, time
from racelog.agents.exact import ExactConfig, evaluate_exact
from racelog.agents.policy import builtin_agent
try:
    from racelog.model.limits import closure_bound
except ImportError:  # a tree from before the bound
    closure_bound = lambda track, speed: 0
from racelog.model.oracles import oracle_for
from racelog.model.track import load_map
track = load_map(sys.argv[1])
t0 = time.process_time()
oracle = oracle_for(track, 5, 0.1)
t1 = time.process_time()
evaluate_exact(track, [builtin_agent("expert", track, 5, 0.1, 0)], ExactConfig())
t2 = time.process_time()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"states": oracle.n_states, "bound": closure_bound(track, 5),
                  "build_s": t1 - t0, "exact_s": t2 - t1, "rss_gb": rss / 1e9,
                  "bytes_per_state": rss / oracle.n_states}))
"""


def open_map(n: int, folder: Path) -> Path:
    path = folder / f"open{n}.track"
    rows = ["g" * n] + ["." * n] * (n - 2) + ["s" * n]
    path.write_text(f"dim: {n} {n}\n" + "\n".join(rows) + "\n")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--maps", default="barto-small,barto-big,ring")
    p.add_argument("--open", default="30,50,80,120", help="sizes N of open N x N maps")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        maps = [m for m in args.maps.split(",") if m]
        maps += [str(open_map(int(n), Path(tmp))) for n in args.open.split(",") if n]
        head = ["map", "states", "bound", "build CPU s", "exact CPU s (6 settings)",
                "peak RSS GB", "bytes a state"]  # fmt: skip
        print("| " + " | ".join(head) + " |")
        print("|---|---|---|---|---|---|---|")
        for m in maps:
            cmd = [sys.executable, "-P", "-c", ONE, m]
            out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ)
            if out.returncode:
                print(f"| {Path(m).stem} | failed: {out.stderr.strip().splitlines()[-1]} |")
                continue
            r = json.loads(out.stdout)
            cells = [f"{r['states']:,}", f"{r['bound']:,}", f"{r['build_s']:.2f}",
                     f"{r['exact_s']:.2f}", f"{r['rss_gb']:.2f}",
                     f"{r['bytes_per_state']:.0f}"]  # fmt: skip
            print(f"| {Path(m).stem} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
