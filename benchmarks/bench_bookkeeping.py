"""CPU seconds of racelog's bookkeeping commands (tag, show, diff, rm, compact, runs, a
bad option) on a root of many runs, under each commit's code: each ``--tree`` (a checkout
of a commit) first on ``PYTHONPATH``, interleaved for ``--repeats`` rounds, each command in
a fresh copy of the root; per tree the median CPU seconds (user + system) of the process.

    .venv/bin/python benchmarks/bench_bookkeeping.py --tree /tmp/before --tree . --runs 100
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

COMMANDS = {
    "tag": ["tag", "r7", "team=a"],
    "show": ["show", "r7"],
    "diff": ["diff", "r7", "r8"],
    "rm": ["rm", "r7"],
    "compact": ["compact", "r7"],
    "runs": ["runs"],
    "bad option": ["record", "dqn", "--episodes", "-1"],
}


def make_root(folder: Path, runs: int) -> Path:
    """A root of ``runs`` small evaluation runs (copies of one under new ids)."""
    import json

    import racelog

    root = folder / "root"
    racelog.evaluate(["expert"], map="barto-small", episodes=20, settings="NS-ZV-D",
                     root=root, name="r0", progress=False)  # fmt: skip
    for i in range(1, runs):
        dst = root / f"r{i}"
        shutil.copytree(root / "r0", dst)
        m = json.loads((dst / "run.json").read_text())
        m["run_id"] = dst.name
        (dst / "run.json").write_text(json.dumps(m))
    racelog.refresh_catalog(root, rebuild=True)
    return root


def cpu_of(tree: Path, args: list[str], root: Path) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    env = dict(os.environ, PYTHONPATH=str(tree))
    subprocess.run([sys.executable, "-m", "racelog", *args, "--root", str(root)], env=env,
                   cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tree", action="append", type=Path, required=True)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="racelog-bench-books-"))
    try:
        base = make_root(work, args.runs)
        times: dict[tuple[str, int], list[float]] = {}
        for _ in range(args.repeats):
            for name, cmd in COMMANDS.items():
                for i, tree in enumerate(args.tree):
                    root = work / "copy"
                    shutil.rmtree(root, ignore_errors=True)
                    shutil.copytree(base, root, symlinks=True)
                    times.setdefault((name, i), []).append(cpu_of(tree.resolve(), cmd, root))
        trees = [str(t) for t in args.tree]
        print(f"{'command':<12} " + " ".join(f"{t[-14:]:>14}" for t in trees) + "   ratio")
        for name in COMMANDS:
            meds = [statistics.median(times[name, i]) for i in range(len(trees))]
            ratio = meds[-1] / meds[0] if meds[0] else float("nan")
            print(f"{name:<12} " + " ".join(f"{m:>12.2f} s" for m in meds) + f"   {ratio:.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
