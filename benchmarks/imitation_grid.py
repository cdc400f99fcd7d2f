"""The imitation grid of the paper: 6 data sets x {lr, lda, mlp, dagger}, every run
recorded and evaluated (best snapshot + expert + optimal, 6 settings), in N parallel lanes.

Prints the wall time and the success table of each run's best agent (goal rate per
setting), taken with DuckDB from the recorded runs.

    .venv/bin/python benchmarks/imitation_grid.py --root recordings/grid --lanes 2
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from racelog.learners.datasets import RECIPES
from racelog.store.queries import format_table, run_query


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--root", default="recordings/grid")
    p.add_argument("--lanes", type=int, default=2)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--extra", default="", help="extra options for every run, e.g. '--size 20000'")
    args = p.parse_args()
    root = Path(args.root)
    jobs = [(learner, recipe) for learner in ("dagger", "mlp", "lr", "lda") for recipe in RECIPES]

    def run(job):
        learner, recipe = job
        name = f"{learner}-{recipe}"
        if (root / name / "run.json").is_file():
            return name, 0.0, 0
        t0 = time.perf_counter()
        cmd = [
            sys.executable,
            "-m",
            "racelog.cli",
            "record",
            learner,
            "--dataset",
            recipe,
            "--map",
            args.map,
            "--root",
            str(root),
            "--name",
            name,
            *args.extra.split(),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        return name, time.perf_counter() - t0, proc.returncode

    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.lanes) as pool:
        for name, secs, rc in pool.map(run, jobs):
            print(f"  {name:<18} {secs:7.1f} s  exit {rc}", flush=True)
    print(f"grid of {len(jobs)} runs in {time.perf_counter() - t0:.0f} s with {args.lanes} lanes")
    cols, rows = run_query(
        "PIVOT (SELECT split_part(agent, ':', 1) AS run, setting, "
        "round(avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END), 4) AS goal_rate "
        "FROM episodes WHERE phase = 'eval' AND agent LIKE '%:best' GROUP BY ALL) "
        "ON setting USING first(goal_rate) ORDER BY run",
        root,
    )
    print(format_table(cols, rows))


if __name__ == "__main__":
    main()
