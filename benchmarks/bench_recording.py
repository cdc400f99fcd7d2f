"""Recording throughput and overhead: the same batched evaluation with recording on and off.

Evaluates the built-in expert on the six settings (shared starts and noise) and
reports median wall times of `--repeats` interleaved runs, the number of step
rows recorded, step rows per second with recording on, and the on/off ratio. With
`--stages`, also where recording's time goes: each stage of the recording path timed
alone (median of `--repeats`) on the rows of one recorded evaluation, beside the
evaluation itself. With `--cpu`, recording's CPU (this process and its writer
process, on minus off) against the bare encoders' floor: `pq.write_table` (zstd) of the
run's tables and an MCAP file of its messages written by the mcap library, nothing else;
and the same measured directly, without the evaluation's own noise in the difference: the
calls the evaluation makes of its recorder, kept once and made again into a `Recorder`
(CPU of both processes), plus the action classes the evaluation computes only when it
records.

    .venv/bin/python benchmarks/bench_recording.py [--stages] [--cpu | --direct]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from timing import median_seconds

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.oracles import oracle_for
from racelog.model.track import load_map
from racelog.store.recorder import Recorder
from racelog.store.schema import BUFFERED, TABLES, stored_dtype
from racelog.store.writer import Arena, RunLog, discard, mcap_messages, stage_tables, unpack


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--agent", default="expert")
    p.add_argument("--episodes", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--stages", action="store_true", help="time each stage of recording alone")
    p.add_argument("--cpu", action="store_true", help="recording's CPU against the encoders'")
    p.add_argument("--direct", action="store_true", help="only the direct CPU measure of --cpu")
    args = p.parse_args()
    track = load_map(args.map)
    cfg = EvalConfig(episodes=args.episodes)
    oracle_for(track, cfg.speed_bound, cfg.noise_prob)  # built once, outside the timings
    agent = builtin_agent(args.agent, track, cfg.speed_bound, cfg.noise_prob, 0)
    if args.direct:
        direct_against_floor(track, agent, cfg, args.repeats)
        return
    off, on, rows = [], [], 0
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        evaluate(track, [agent], cfg)
        off.append(time.perf_counter() - t0)
        root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
        t0 = time.perf_counter()
        with Recorder(root, "bench", {}, 0, track) as rec:
            evaluate(track, [agent], cfg, rec)
        on.append(time.perf_counter() - t0)
        rows = rec.counts["steps"]
        shutil.rmtree(root)
    t_off, t_on = statistics.median(off), statistics.median(on)
    print(f"{args.agent} on 6 x {args.episodes} episodes of {args.map}: {rows:,} step rows")
    print(f"  recording off  {t_off:.2f} s")
    print(f"  recording on   {t_on:.2f} s  ({rows / t_on:,.0f} recorded steps/s end to end)")
    print(f"  recording only {t_on - t_off:.2f} s  ({rows / max(t_on - t_off, 1e-9):,.0f} steps/s)")
    print(f"  on / off       {t_on / t_off:.2f}x")
    if args.stages:
        stages(track, agent, cfg, args.repeats, t_off)
    if args.cpu:
        cpu_against_floor(track, agent, cfg, args.repeats)
        direct_against_floor(track, agent, cfg, args.repeats)


def _recorded_runs(run: Path) -> dict[str, list[tuple[dict, dict]]]:
    """A recorded run's steps and episodes as the recorder receives them: runs of rows
    sharing (phase, agent, setting), numpy columns as buffered (action indices, not
    accelerations)."""
    import pyarrow.parquet as pq

    from racelog.model.physics import ACTIONS

    index = {(int(ax), int(ay)): i for i, (ax, ay) in enumerate(ACTIONS)}
    lookup = np.full((3, 3), -1, dtype=np.int8)
    for (ax, ay), i in index.items():
        lookup[ax + 1, ay + 1] = i
    out = {}
    for table in ("steps", "episodes"):
        data = pq.read_table(run / table).to_pydict()
        keys = list(zip(data["phase"], data["agent"], data["setting"], strict=True))
        runs = []
        for key in dict.fromkeys(keys):
            rows = np.array([k == key for k in keys])
            cols = {}
            for name in BUFFERED[table]:
                if name in data:
                    values = np.asarray(data[name])[rows]
                    if name in ("outcome", "action_class"):
                        codes = {
                            "steps": ("running", "goal", "crash"),
                            "episodes": ("timeout", "goal", "crash"),
                        }[table]
                        codes = codes if name == "outcome" else ("optimal", "secure", "fatal")
                        values = np.array([codes.index(v) if v in codes else -1 for v in values])
                    cols[name] = values.astype(stored_dtype(TABLES[table], name))
            if table == "steps":
                ax, ay = (np.asarray(data[c])[rows] for c in ("applied_ax", "applied_ay"))
                cols["applied_action"] = lookup[ax + 1, ay + 1]
                for c in ("ax", "ay", "applied_ax", "applied_ay"):
                    cols.pop(c, None)
            constants = dict(zip(("phase", "agent", "setting"), key, strict=True))
            runs.append((constants, cols))
        out[table] = runs
    return out


def stages(track, agent, cfg, repeats: int, t_off: float) -> None:
    """Each stage of the recording path alone, on one evaluation's rows."""
    root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
    try:
        with Recorder(root, "bench", {}, 0, track, max_rows=1 << 24) as rec:
            evaluate(track, [agent], cfg, rec)
        tables = _recorded_runs(rec.path)
        rows = sum(len(next(iter(c.values()))) for _, c in tables["steps"])
        scratch = root / "scratch"
        (scratch / "steps").mkdir(parents=True)
        (scratch / "episodes").mkdir()
        arenas = {t: Arena(t, 1 << 24) for t in tables}

        def copy():
            for t, runs in tables.items():
                arenas[t].clear()
                for constants, cols in runs:
                    arenas[t].append({"run_id": "bench", **constants}, cols, len(cols["episode"]))

        def hand_over():
            for t, arena in arenas.items():
                (scratch / f".columns-{t}").unlink(missing_ok=True)
                layouts[t] = arena.write_to(scratch / f".columns-{t}")

        layouts: dict = {}
        copy()
        hand_over()
        merged = unpack(scratch, layouts)
        messages = mcap_messages(merged)

        def mcap_write():
            log = RunLog(scratch)
            log.append(messages, 0)
            log.close()
            log.path.unlink()

        timed = [
            ("copy into the part's columns (recording process)", copy),
            ("hand-over files (recording process)", hand_over),
            ("map the hand-over (writer)", lambda: unpack(scratch, layouts)),
            ("Parquet: Arrow tables and files (writer)",
             lambda: discard(stage_tables(scratch, 1, merged))),
            ("MCAP: protobuf encoding (writer)", lambda: mcap_messages(merged)),
            ("MCAP: chunks, LZ4 and CRC (writer)", mcap_write),
        ]  # fmt: skip
        print(f"stages, {rows:,} step rows, median of {repeats} (the evaluation: {t_off:.3f} s)")
        total = 0.0
        for name, fn in timed:
            t = median_seconds(fn, repeats)
            total += t
            print(f"  {name:<52} {t:.3f} s  {1e9 * t / rows:5.0f} ns a step row")
        print(f"  {'all stages':<52} {total:.3f} s  {total / t_off:.2f}x the evaluation")
    finally:
        shutil.rmtree(root)


def _process_cpu(pid: int) -> float:
    """User + system CPU seconds of a live process (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _recorded_cpu(track, agent, cfg, root: Path, compact: bool) -> tuple[float, float, Path]:
    """CPU of one recorded evaluation: this process's (Recorder start to close, its
    catalog update and, with ``compact``, its compaction included) and its writer
    process's; the run's folder."""
    import racelog.store.writer_process as wp

    c0 = time.process_time()
    rec = Recorder(root, "bench", {}, 0, track, compact=compact)
    writer = rec._process.pid
    w0 = _process_cpu(writer)
    with rec:
        evaluate(track, [agent], cfg, rec)
    here = time.process_time() - c0
    assert any(p.pid == writer for p in wp._IDLE_WRITERS), "the writer process was not kept"
    return here, _process_cpu(writer) - w0, rec.path


def _floor_cpu(run: Path) -> float:
    """CPU of the bare encoders on a recorded run's rows: one ``pq.write_table`` (zstd)
    per table and one MCAP file of the run's messages through the mcap library."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from bench_mcap import rewrite, run_messages
    from mcap.writer import CompressionType

    from racelog.store.parts import table_files

    tables = {
        t: pa.concat_tables(pq.ParquetFile(f).read() for f in files).unify_dictionaries()
        for t in TABLES
        if (files := table_files(run, t))
    }
    messages = run_messages(run)
    out = run.parent / "floor"
    out.mkdir()
    c0 = time.process_time()
    for t, table in tables.items():
        pq.write_table(table, out / f"{t}.parquet", compression="zstd")
    rewrite(messages, out / "run.mcap", CompressionType.LZ4)
    return time.process_time() - c0


class RecorderCalls:
    """Stands in for a Recorder: keeps every call made of it (a recording's inputs), to
    be made again into a real one; the arrays are the rollout's own (never changed after)."""

    def __init__(self):
        self.calls: list[tuple[str, tuple, dict]] = []

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *args, **kwargs: self.calls.append((name, args, kwargs))


def _classes_cpu(track, cfg, calls: RecorderCalls) -> float:
    """CPU of the action classes of the kept moves (computed only when recording)."""
    oracle = oracle_for(track, cfg.speed_bound, cfg.noise_prob)
    moves = [a for name, a, _ in calls.calls if name == "moves" and a[-1] is not None]
    c0 = time.process_time()
    for args in moves:
        oracle.action_class(args[5], args[6])
    return time.process_time() - c0


def _replayed_cpu(track, calls: RecorderCalls, root: Path) -> tuple[float, float, Path]:
    """CPU of a Recorder given the kept calls (start to close), and of its writer."""
    import racelog.store.writer_process as wp

    c0 = time.process_time()
    rec = Recorder(root, "bench", {}, 0, track)
    writer = rec._process.pid
    w0 = _process_cpu(writer)
    with rec:
        for name, args, kwargs in calls.calls:
            getattr(rec, name)(*args, **kwargs)
    here = time.process_time() - c0
    assert any(p.pid == writer for p in wp._IDLE_WRITERS), "the writer process was not kept"
    return here, _process_cpu(writer) - w0, rec.path


def direct_against_floor(track, agent, cfg, repeats: int) -> None:
    """Recording's CPU measured directly (the kept calls made again, both processes, and
    the action classes) against the bare encoders' on the same run."""
    calls = RecorderCalls()
    evaluate(track, [agent], cfg, calls)
    here, writer, classes, floor = [], [], [], []
    for k in range(repeats + 1):  # the first round starts the writer process: not counted
        root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
        try:
            t_here, t_writer, run = _replayed_cpu(track, calls, root)
            t_floor = _floor_cpu(run)
            t_classes = _classes_cpu(track, cfg, calls)
        finally:
            shutil.rmtree(root)
        if k:
            here.append(t_here), writer.append(t_writer), classes.append(t_classes)
            floor.append(t_floor)
    m = statistics.median
    total = [h + w + c for h, w, c in zip(here, writer, classes, strict=True)]
    print(f"CPU seconds measured directly, median of {repeats}")
    print(f"  recorder given the calls: here     {m(here):.3f}")
    print(f"                            writer   {m(writer):.3f}")
    print(f"  action classes                     {m(classes):.3f}")
    print(f"  recording                          {m(total):.3f}")
    print(f"  bare encoders (Parquet + MCAP)     {m(floor):.3f}")
    print(f"  recording / encoders               {m(total) / m(floor):.2f}x")


def cpu_against_floor(track, agent, cfg, repeats: int) -> None:
    """Recording's CPU (on minus off, both processes) against the bare encoders', with
    the run's compaction and without."""
    off, here, writer, floor, bare = [], [], [], [], []
    for k in range(repeats + 1):  # the first round starts the writer process: not counted
        c0 = time.process_time()
        evaluate(track, [agent], cfg)
        root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
        try:
            t_off = time.process_time() - c0
            t_here, t_writer, run = _recorded_cpu(track, agent, cfg, root, compact=True)
            t_floor = _floor_cpu(run)
            b_here, b_writer, _ = _recorded_cpu(track, agent, cfg, root / "parts", compact=False)
        finally:
            shutil.rmtree(root)
        if k:
            off.append(t_off), here.append(t_here), writer.append(t_writer), floor.append(t_floor)
            bare.append(b_here + b_writer - t_off)
    m = statistics.median
    extra = [h + w - o for h, w, o in zip(here, writer, off, strict=True)]
    print(f"CPU seconds, median of {repeats} (the writer process already started)")
    print(f"  evaluation, recording off          {m(off):.3f}")
    print(f"  evaluation, recording on: here     {m(here):.3f}")
    print(f"                            writer   {m(writer):.3f}")
    print(f"  recording (on minus off)           {m(extra):.3f}")
    print(f"  bare encoders (Parquet + MCAP)     {m(floor):.3f}")
    print(f"  recording / encoders               {m(extra) / m(floor):.2f}x")
    print(f"  without compaction (on minus off)  {m(bare):.3f}  {m(bare) / m(floor):.2f}x")


if __name__ == "__main__":
    main()
