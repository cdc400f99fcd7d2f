"""Queries as runs pile up: roots of N short runs, racelog's query against plain DuckDB.

Builds (once, under --dir) roots of each size in --sizes, every run a short evaluation
recorded through ``Recorder`` (--episodes episodes of the expert in two settings), then
prints per size the median of --repeats: ``run_query("success_rate")`` in this process
(CPU seconds), the same over one named run, and plain DuckDB globbing the episode files
with the same SQL. Run it with each commit's interpreter side by side to compare.

    .venv/bin/python benchmarks/bench_scale.py --sizes 1,100,1000 --dir /tmp/scale
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import duckdb
from timing import median_seconds

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.resources import QUERIES_DIR
from racelog.store.queries import run_query
from racelog.store.recorder import Recorder


def build(root: Path, n: int, episodes: int) -> None:
    """A root of ``n`` evaluation runs (kept: made once per size)."""
    have = len(list(root.glob("*/run.json"))) if root.is_dir() else 0
    track = load_map("barto-small")
    expert = builtin_agent("expert", track, 5, 0.1, 0)
    cfg = EvalConfig(settings=("NS-ZV-N", "RS-ZV-N"), episodes=episodes)
    for k in range(have, n):
        with Recorder(root, "eval", {"map": track.name}, k, track, name=f"run-{k:05d}") as rec:
            evaluate(track, [expert], cfg, rec)


def cpu_seconds(fn, repeats: int) -> float:
    return median_seconds(fn, repeats, clock=time.process_time)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="1,100,1000")
    p.add_argument("--dir", default="/tmp/racelog-scale")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    sql = (QUERIES_DIR / "success_rate.sql").read_text()
    print("runs  racelog CPU s  one named run CPU s  plain DuckDB CPU s  ratio")
    for n in (int(s) for s in args.sizes.split(",")):
        root = Path(args.dir) / f"root-{n}"
        build(root, n, args.episodes)
        ours = cpu_seconds(lambda root=root: run_query("success_rate", root), args.repeats)
        one = cpu_seconds(
            lambda root=root: run_query("success_rate", root, ["run-00000"]), args.repeats
        )
        glob = str(root / "*" / "episodes" / "*.parquet")
        plain_sql = sql.replace("FROM episodes", f"FROM read_parquet('{glob}')")
        plain = cpu_seconds(lambda q=plain_sql: duckdb.connect().sql(q).fetchall(), args.repeats)
        print(f"{n:5d}  {ours:13.3f}  {one:19.3f}  {plain:18.3f}  {ours / plain:5.2f}")


if __name__ == "__main__":
    main()
