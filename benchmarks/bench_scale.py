"""Queries as runs pile up: roots of N short runs, racelog's query against plain DuckDB.

Builds (once, under --dir) a root of min(largest size in --sizes, --record) runs, every
run a short evaluation recorded through ``Recorder`` (--episodes episodes of the expert
in two settings); smaller roots are copies of its first runs, larger ones repeat them
under new names (their Parquet files hard links, each with a run.json of its own). Then
prints per size, in CPU seconds: the first ``run_query("success_rate")`` in this process
over a root without a catalog (store.catalog: the query makes it), the median of
--repeats after it, the same over one named run, the whole ``racelog query
success_rate`` process, plain DuckDB globbing the episode files with the same SQL, and
DuckDB over one file holding every run's episodes (the floor); and the Parquet bytes a
step row. Run it with each commit's code side by side (each builds its own roots: a
commit that compacts writes other files):

    PYTHONPATH=.:benchmarks .venv/bin/python -P benchmarks/bench_scale.py --dir /tmp/scale
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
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


def copy_first(big: Path, root: Path, n: int, recorded: int) -> None:
    """A root of ``n`` runs (kept): the first of ``big``, repeated when it has fewer."""
    if root.is_dir():
        return
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for k in range(n):
        source, name = big / f"run-{k % recorded:05d}", f"run-{k:05d}"
        shutil.copytree(source, tmp / name, copy_function=os.link, ignore=_manifest)
        manifest = json.loads((source / "run.json").read_text())
        (tmp / name / "run.json").write_text(json.dumps({**manifest, "run_id": name}))
    tmp.rename(root)


def _manifest(folder: str, names: list[str]) -> list[str]:
    return ["run.json"] if "run.json" in names else []


def cpu_seconds(fn, repeats: int) -> float:
    return median_seconds(fn, repeats, clock=time.process_time)


def child_cpu_seconds(cmd: list[str], repeats: int) -> float:
    """Median CPU seconds (user + system) of a command's whole process tree."""

    def used() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    def run() -> None:
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)

    return median_seconds(run, repeats, clock=used)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="1,10,100,1000,10000")
    p.add_argument("--record", type=int, default=1000, help="runs recorded; more are copies")
    p.add_argument("--dir", default="/tmp/racelog-scale")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    sql = (QUERIES_DIR / "success_rate.sql").read_text()
    sizes = sorted(int(s) for s in args.sizes.split(","))
    recorded = min(sizes[-1], args.record)
    big = Path(args.dir) / f"root-{recorded}"
    build(big, recorded, args.episodes)
    print(
        "  runs  first query  in process  one named run  racelog query  plain DuckDB  "
        "one file  in process / one file  step B/row"
    )
    for n in sizes:
        root = big if n == recorded else Path(args.dir) / f"root-{n}"
        copy_first(big, root, n, recorded)
        shutil.rmtree(root / ".catalog", ignore_errors=True)
        start = time.process_time()
        run_query("success_rate", root)
        first = time.process_time() - start
        ours = cpu_seconds(lambda root=root: run_query("success_rate", root), args.repeats)
        one = cpu_seconds(
            lambda root=root: run_query("success_rate", root, ["run-00000"]), args.repeats
        )
        cmd = [sys.executable, "-m", "racelog", "query", "success_rate", "--root", str(root)]
        process = child_cpu_seconds(cmd, args.repeats)
        glob = str(root / "*" / "episodes" / "*.parquet")
        plain_sql = sql.replace("FROM episodes", f"FROM read_parquet('{glob}')")
        plain = cpu_seconds(lambda q=plain_sql: duckdb.connect().sql(q).fetchall(), args.repeats)
        single = root.with_name(root.name + "-episodes.parquet")
        if not single.is_file():
            duckdb.sql(f"COPY (SELECT * FROM read_parquet('{glob}')) TO '{single}'")
        floor_sql = sql.replace("FROM episodes", f"FROM read_parquet('{single}')")
        floor = cpu_seconds(lambda q=floor_sql: duckdb.connect().sql(q).fetchall(), args.repeats)
        steps = list(root.glob("*/steps/*.parquet"))
        rows = duckdb.sql(
            f"SELECT count(*) FROM read_parquet({[str(f) for f in steps]})"
        ).fetchall()[0][0]
        per_row = sum(f.stat().st_size for f in steps) / max(rows, 1)
        print(
            f"{n:6d}  {first:11.3f}  {ours:10.3f}  {one:13.3f}  {process:13.3f}  "
            f"{plain:12.3f}  {floor:8.3f}  {ours / floor:21.2f}  {per_row:10.2f}"
        )


if __name__ == "__main__":
    main()
