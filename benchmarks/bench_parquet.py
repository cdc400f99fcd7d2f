"""Parquet options for a run's step parts: bytes a row, encoding CPU and DuckDB's scan.

Records the built-in expert on the six settings once (one part), then writes its step
table with each option set in turn (interleaved, `--repeats` rounds) and prints per set
the bytes a step row, the median CPU seconds of the write (ns a row) and of a DuckDB
aggregate over the file, each also as a ratio to racelog's own writer options
(`racelog.store.writer.PARQUET_OPTIONS`). The last row is the file compaction makes of
the run's parts (`racelog.store.parts`: the same options, rows sorted within row groups).

    .venv/bin/python benchmarks/bench_parquet.py [--episodes 10000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import duckdb
import pyarrow.parquet as pq

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.oracles import oracle_for
from racelog.model.track import load_map
from racelog.store.parts import ROW_GROUP_ROWS, sort_rows
from racelog.store.recorder import Recorder
from racelog.store.writer import PARQUET_OPTIONS, parquet_options

VARIANTS = {
    "lz4, dictionary for strings": {"compression": "lz4", "use_dictionary": "strings"},
    "lz4, dictionary everywhere": {"compression": "lz4", "use_dictionary": True},
    "zstd 1, dictionary for strings": {
        "compression": "zstd",
        "compression_level": 1,
        "use_dictionary": "strings",
    },
    "zstd 1, dictionary everywhere": {
        "compression": "zstd",
        "compression_level": 1,
        "use_dictionary": True,
    },
    "zstd 3, dictionary everywhere": {
        "compression": "zstd",
        "compression_level": 3,
        "use_dictionary": True,
    },
}
COMPACTED = "compacted: writer's, rows sorted"
SCAN = (
    "SELECT agent, setting, count(*), avg(reward), count(*) FILTER (WHERE outcome = 'goal') "
    "FROM read_parquet(?) GROUP BY ALL"
)


def _compacted(table, name: str):
    """The rows as compaction orders them: sorted within each row group."""
    import pyarrow as pa

    groups = range(0, table.num_rows, ROW_GROUP_ROWS)
    return pa.concat_tables([sort_rows(table.slice(i, ROW_GROUP_ROWS), name) for i in groups])


def _cpu(fn, *args) -> float:
    t0 = time.process_time()
    fn(*args)
    return time.process_time() - t0


def _scan(con: duckdb.DuckDBPyConnection, path: Path) -> None:
    con.execute(SCAN, [str(path)]).fetchall()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--episodes", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    track = load_map(args.map)
    cfg = EvalConfig(episodes=args.episodes)
    oracle_for(track, cfg.speed_bound, cfg.noise_prob)
    agent = builtin_agent("expert", track, cfg.speed_bound, cfg.noise_prob, 0)
    root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
    try:
        with Recorder(root, "bench", {}, 0, track, max_rows=1 << 24, compact=False) as rec:
            evaluate(track, [agent], cfg, rec)
        table = pq.read_table(rec.path / "steps", schema=pq.read_schema(
            next((rec.path / "steps").glob("part-*.parquet"))))  # fmt: skip
        rows = table.num_rows
        compacted = _compacted(table, "steps")
        variants = {"racelog's writer": PARQUET_OPTIONS, **VARIANTS}
        variants[COMPACTED] = PARQUET_OPTIONS
        size, write, scan = {}, {k: [] for k in variants}, {k: [] for k in variants}
        con = duckdb.connect()
        for _ in range(args.repeats):
            for name, variant in variants.items():
                path = root / f"{len(size)}-{abs(hash(name))}.parquet"
                opts = parquet_options(table.schema, variant)
                if name == COMPACTED:
                    opts["row_group_size"] = ROW_GROUP_ROWS
                rows_of = compacted if name == COMPACTED else table
                write[name].append(_cpu(functools.partial(pq.write_table, **opts), rows_of, path))
                size[name] = path.stat().st_size
                scan[name].append(_cpu(_scan, con, path))
                path.unlink()
        base_w = statistics.median(write["racelog's writer"])
        base_s = statistics.median(scan["racelog's writer"])
        print(f"{rows:,} step rows of the expert, 6 x {args.episodes} episodes of {args.map}; "
              f"CPU medians of {args.repeats}")  # fmt: skip
        print(f"{'options':<32} {'B/row':>6} {'write ns/row':>13} {'ratio':>6} "
              f"{'scan ns/row':>12} {'ratio':>6}")  # fmt: skip
        for name in variants:
            w, s = statistics.median(write[name]), statistics.median(scan[name])
            print(f"{name:<32} {size[name] / rows:6.2f} {1e9 * w / rows:13.0f} {w / base_w:6.2f} "
                  f"{1e9 * s / rows:12.0f} {s / base_s:6.2f}")  # fmt: skip
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
