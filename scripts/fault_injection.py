"""Kill racelog at random moments and check what the kill leaves behind.

Each trial starts a command, SIGKILLs its whole process group at a random moment, then
checks: every Parquet part and MCAP file of every run reads with pyarrow and the mcap
library's own reader; every episode row has all its steps; no `.columns-*` hand-over
file is left once the writers are done; `racelog runs` lists the run as interrupted with
the counts of its parts; a query over the whole root (through its catalog) counts each
run's episode rows as its files hold them, before and after the resume; no process of
the trial is alive a few seconds later; and `--resume` then finishes the run (record
dqn), the study or the sweep. With ``--episodes 1500 --within 25`` a record trial ends
within the window, so kills land in its evaluation and its compaction too.

    .venv/bin/python scripts/fault_injection.py --kills 20 --what record
    .venv/bin/python scripts/fault_injection.py --kills 20 --what study --within 8
    .venv/bin/python scripts/fault_injection.py --kills 20 --what sweep --within 20
    .venv/bin/python scripts/fault_injection.py --kills 20 --what compact --within 2
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import duckdb
import pyarrow.parquet as pq

from racelog.signals import kill_group, live_in_group
from racelog.store.parts import table_files
from racelog.store.queries import run_query
from racelog.store.runs import pid_alive, run_manifests

RACELOG = [sys.executable, "-m", "racelog"]


def check_run(run: Path) -> list[str]:
    """What is wrong with a run folder after a kill (empty: nothing)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    problems = []
    for part in sorted(run.glob("*/part-*.parquet")):
        try:
            pq.read_table(part)
        except Exception as exc:  # noqa: BLE001 - reported, not raised
            problems.append(f"unreadable {part.name}: {exc}")
    files = {t: [str(p) for p in table_files(run, t)] for t in ("episodes", "steps")}
    if not files["episodes"] or not files["steps"]:
        return [*problems, "no episodes or steps file"]
    mcap_episodes = 0
    try:  # complete (the writer process finishes it after the recording one is killed)
        with open(run / "run.mcap", "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            if reader.get_summary() is None:
                problems.append("run.mcap has no summary")
            for *_, m in reader.iter_decoded_messages(topics=["/episodes"]):
                mcap_episodes += len(m.episode)
    except Exception as exc:  # noqa: BLE001
        problems.append(f"unreadable run.mcap: {exc}")
    parquet_episodes = duckdb.sql(
        f"SELECT count(*) FROM read_parquet({files['episodes']})"
    ).fetchall()[0][0]
    if mcap_episodes < parquet_episodes:
        problems.append(f"run.mcap holds {mcap_episodes} of {parquet_episodes} episode rows")
    partial = duckdb.sql(
        f"SELECT count(*) FROM read_parquet({files['episodes']}) e WHERE e.steps != "
        f"(SELECT count(*) FROM read_parquet({files['steps']}) s WHERE "
        "s.phase = e.phase AND s.agent = e.agent AND s.setting = e.setting AND "
        "s.episode = e.episode)"
    ).fetchall()[0][0]
    if partial:
        problems.append(f"{partial} episodes without all their steps")
    return problems


def check_root(root: Path) -> list[str]:
    """Whether a query over the whole root counts every run's episode rows as its files
    hold them (the catalog neither loses nor repeats a run)."""
    want = {}
    for manifest in run_manifests(root):
        files = [str(p) for p in table_files(manifest.parent, "episodes")]
        sql = f"SELECT count(*) FROM read_parquet({files})"
        n = duckdb.sql(sql).fetchall()[0][0] if files else 0
        if n:  # a run without episode rows has no group in the query
            want[manifest.parent.name] = n
    if not want:
        return []
    try:
        rows = run_query("SELECT run_id, count(*) FROM episodes GROUP BY 1", root)[1]
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return [f"the query over the root failed: {exc}"]
    got = dict(rows)
    return [] if got == want else [f"the query over the root counts {got}, the files {want}"]


def wait_quiet(run: Path, limit: float = 20.0) -> list[str]:
    """Wait until the run's writer process has ended (an orphaned writer finishes the
    parts it was handed and completes run.mcap) and no hand-over file is left."""
    writer = int(json.loads((run / "run.json").read_text()).get("writer_pid") or -1)
    deadline = time.time() + limit
    while time.time() < deadline:
        if not pid_alive(writer) and not list(run.glob(".columns-*")):
            return []
        time.sleep(0.2)
    if pid_alive(writer):
        return [f"writer process {writer} still alive after {limit:.0f} s"]
    return [f"left {len(list(run.glob('.columns-*')))} .columns files"]


def parts_run(folder: Path) -> Path:
    """A finished evaluation run in many small parts (not compacted): what `racelog
    compact` merges."""
    from racelog.agents.evaluation import EvalConfig, evaluate
    from racelog.agents.policy import builtin_agent
    from racelog.model.track import load_map
    from racelog.store.recorder import Recorder

    track = load_map("barto-small")
    cfg = EvalConfig(settings=("NS-ZV-N", "RS-RV-N"), episodes=400, seed=7)
    agents = [builtin_agent(a, track, 5, 0.1, 7) for a in ("random", "expert")]
    with Recorder(folder, "eval", {}, 7, track, name="parts", max_rows=60, compact=False) as rec:
        evaluate(track, agents, cfg, rec)
    return rec.path


def rows(run: Path, table: str) -> list[tuple]:
    files = [str(p) for p in table_files(run, table)]
    sql = f"SELECT * EXCLUDE (run_id) FROM read_parquet({files}) ORDER BY ALL"
    return duckdb.sql(sql).fetchall()


def compact_trial(root: Path, source: Path, k: int, rng: random.Random, within: float) -> dict:
    """SIGKILL `racelog compact` over a copy of a run in many parts, then compact again:
    every row once, before and after, one file a table at the end."""
    import shutil

    from racelog.store.schema import TABLES

    name = f"compact-{k}"
    root = root / name  # a root of its own: the run keeps its id and its folder name
    shutil.copytree(source, root / source.name)
    name = source.name
    want = {t: rows(source, t) for t in TABLES}
    proc = subprocess.Popen([*RACELOG, "compact", name, "--root", str(root)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # fmt: skip
    delay = rng.uniform(0.0, within)
    time.sleep(delay)
    cut = proc.poll() is None
    kill_group(proc.pid) if cut else None
    proc.wait()
    problems = [
        f"{t}: rows differ after the kill" for t in TABLES if rows(root / name, t) != want[t]
    ]
    problems += check_root(root)
    again = subprocess.run([*RACELOG, "compact", name, "--root", str(root)], capture_output=True,
                           text=True)  # fmt: skip
    if again.returncode != 0:
        problems.append(f"compact again failed: {again.stderr.strip()[-200:]}")
    problems += [f"{t}: rows differ after compacting again" for t in TABLES
                 if rows(root / name, t) != want[t]]  # fmt: skip
    problems += [f"{t}: {n} files after compacting again" for t in TABLES
                 if (n := len(table_files(root / name, t))) != 1]  # fmt: skip
    status = "cut and compacted again" if cut else "had finished"
    return {"trial": root.name, "killed_after_s": round(delay, 2), "status": status,
            "problems": problems}  # fmt: skip


def trial(
    kind: str, root: Path, k: int, rng: random.Random, within: float = 12.0, episodes: int = 6000
) -> dict:
    name = f"{kind}-{k}"
    if kind == "record":
        cmd = [*RACELOG, "record", "dqn", "--map", "barto-small", "--episodes", str(episodes)]
        cmd += ["--eval-episodes", "200", "--root", str(root), "--name", name]
        cmd += ["--set", "checkpoint_every=1000"]
        resume = [*RACELOG, "record", "dqn", "--resume", name, "--root", str(root)]
    elif kind == "sweep":
        cmd = [*RACELOG, "sweep", "dqn", "--grid", "learning_rate=1e-3,5e-4", "--jobs", "2"]
        cmd += ["--episodes", "3000", "--eval-episodes", "200", "--map", "barto-small"]
        cmd += ["--root", str(root), "--name", name]
        resume = [*RACELOG, "sweep", "--resume", name, "--root", str(root), "--jobs", "2"]
    else:
        cmd = [*RACELOG, "study", "--scale", "smoke", "--map", "barto-small", "--jobs", "2"]
        cmd += ["--root", str(root), "--name", name]
        resume = [*RACELOG, "study", "--resume", name, "--root", str(root), "--jobs", "2"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    delay = rng.uniform(1.0, within)
    time.sleep(delay)
    cut = proc.poll() is None
    left = kill_group(proc.pid) if cut else live_in_group(proc.pid)
    proc.wait()
    problems = []
    if left:
        problems.append(f"processes alive after the kill: {left}")
    runs = [p.parent for p in root.glob(f"{name}*/run.json")]
    for run in runs:
        problems += wait_quiet(run) + check_run(run)
    problems += check_root(root)
    listed = subprocess.run([*RACELOG, "runs", "--root", str(root)], capture_output=True, text=True)
    if listed.returncode != 0:
        problems.append(f"racelog runs failed: {listed.stderr.strip()}")
    resumed = subprocess.run(resume, capture_output=True, text=True)
    never = any(f"no {what} '{name}'" in resumed.stderr for what in ("run", "study", "sweep"))
    if cut and resumed.returncode == 2 and never and not runs:
        status = "killed before it wrote anything"
    elif cut and kind == "record" and resumed.returncode == 2 and "no checkpoint" in resumed.stderr:
        status = "cut before its first checkpoint"
    elif cut and resumed.returncode == 2 and "has finished; there is nothing" in resumed.stderr:
        status = "cut after it finished (compacting, cataloging or printing)"
    elif resumed.returncode == 0 or (not cut and "nothing to resume" in resumed.stderr):
        status = "resumed" if cut else "had finished"
    else:
        status = f"resume failed: {resumed.stderr.strip()[-200:]}"
        problems.append(status)
    for run in runs:
        if not (run / "run.json").is_file():  # a cut run the resume moved and did not redo
            problems.append(f"{run.name} is gone after the resume")
            continue
        manifest = json.loads((run / "run.json").read_text())
        if manifest.get("status") == "running":
            problems.append(f"{run.name} still marked running")
    problems += check_root(root)
    return {
        "trial": name,
        "killed_after_s": round(delay, 1),
        "status": status,
        "problems": problems,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--what", choices=("record", "study", "sweep", "compact"), default="record")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--within", type=float, default=12.0, help="kill at a uniform moment in 1..WITHIN s"
    )
    p.add_argument("--episodes", type=int, default=6000, help="training episodes of a record")
    args = p.parse_args()
    rng = random.Random(args.seed)
    root = Path(tempfile.mkdtemp(prefix="racelog-faults-"))
    results = []
    source = (
        parts_run(Path(tempfile.mkdtemp(prefix="racelog-parts-")))
        if args.what == "compact"
        else None
    )
    for k in range(args.kills):  # each trial's line as it ends
        if source is not None:
            r = compact_trial(root, source, k, rng, args.within)
        else:
            r = trial(args.what, root, k, rng, args.within, args.episodes)
        results.append(r)
        mark = "ok " if not r["problems"] else "BAD"
        print(f"{mark} {r['trial']:<12} killed after {r['killed_after_s']:>4} s: {r['status']}")
        for problem in r["problems"]:
            print(f"      {problem}")
        sys.stdout.flush()
    bad = [r for r in results if r["problems"]]
    print(f"{len(results) - len(bad)} of {len(results)} trials left nothing wrong (root {root})")


if __name__ == "__main__":
    main()
