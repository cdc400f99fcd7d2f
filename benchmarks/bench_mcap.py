"""What run.mcap costs a step row, by compression: the expert's evaluation of barto-big
(6 x ``--episodes`` episodes) recorded, then its messages written again with each of the
mcap library's compressions (racelog writes LZ4 in chunks of 4 MiB, ``store.writer.RunLog``),
printing bytes a step row and the CPU of the write (median of ``--repeats``), beside the
run's Parquet step files.

    .venv/bin/python benchmarks/bench_mcap.py
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer
from timing import median_seconds

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.store.parts import table_files
from racelog.store.recorder import Recorder
from racelog.store.writer import read_messages


def run_messages(run: Path) -> list[tuple[str, bytes]]:
    """(topic, encoded message) of a run's run.mcap, in file order."""
    with open(run / "run.mcap", "rb") as fh:
        return [(c.topic, m.data) for _, c, m in read_messages(fh)]


def rewrite(messages, path: Path, compression: CompressionType, chunk_size: int = 4 << 20) -> None:
    """The messages in a new MCAP file, one channel per topic."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=compression, chunk_size=chunk_size)
        w.start()
        channels = {}
        for topic, data in messages:
            if topic not in channels:
                schema = w.register_schema(name=topic, encoding="protobuf", data=b"")
                channels[topic] = w.register_channel(topic, "protobuf", schema)
            w.add_message(channels[topic], log_time=0, data=data, publish_time=0)
        w.finish()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    track = load_map("barto-big")
    cfg = EvalConfig(episodes=args.episodes)
    agent = builtin_agent("expert", track, cfg.speed_bound, cfg.noise_prob, 0)
    root = Path(tempfile.mkdtemp(prefix="racelog-bench-mcap-"))
    try:
        with Recorder(root, "bench", {}, 0, track) as rec:
            evaluate(track, [agent], cfg, rec)
        rows = rec.counts["steps"]
        run = rec.path / "run.mcap"
        messages = run_messages(rec.path)
        steps = sum(f.stat().st_size for f in table_files(rec.path, "steps"))
        print(f"{rows:,} step rows; per step row (run.mcap also holds the episode rows):")
        print(f"  Parquet step files                    {steps / rows:6.2f} B")
        print(f"  run.mcap as recorded (LZ4, 4 MiB)     {run.stat().st_size / rows:6.2f} B")
        out = root / "again.mcap"
        for name, kind in (("none", CompressionType.NONE), ("LZ4", CompressionType.LZ4),
                           ("zstd", CompressionType.ZSTD)):  # fmt: skip
            t = median_seconds(
                lambda k=kind: rewrite(messages, out, k), args.repeats, time.process_time
            )
            size = out.stat().st_size
            print(f"  {name:<5} 4 MiB chunks  {size / rows:6.2f} B  {1e9 * t / rows:5.0f} ns CPU")
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
