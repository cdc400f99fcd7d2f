"""CPU seconds of one racelog command's whole process tree, under each commit's code.

Runs ``racelog ARGS --root R`` with each ``--tree`` (a checkout of a commit, e.g. made
with ``git worktree add``) first on ``PYTHONPATH``, interleaved for ``--repeats`` rounds,
each into a fresh root, and prints per tree the median CPU seconds (user + system of the
process and its children) and the bytes of the run's step files:

    .venv/bin/python benchmarks/bench_command_cpu.py --tree /tmp/before --tree . -- \\
        eval --map barto-big --agent expert --name e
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


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(tree: Path, args: list[str], root: Path) -> float:
    """CPU seconds of ``racelog ARGS --root ROOT`` with ``tree``'s code."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = children_cpu()
    subprocess.run(
        [sys.executable, "-m", "racelog", *args, "--root", str(root)],
        cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    return children_cpu() - before


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tree", action="append", required=True, help="a checkout (repeatable)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then racelog's arguments")
    args = p.parse_args()
    command = [a for a in args.command if a != "--"]
    trees = [Path(t).resolve() for t in args.tree]
    cpu: dict[Path, list[float]] = {t: [] for t in trees}
    size: dict[Path, int] = {}
    work = Path(tempfile.mkdtemp(prefix="racelog-cpu-"))
    try:
        for _ in range(args.repeats):
            for tree in trees:
                root = work / "root"
                cpu[tree].append(run_once(tree, command, root))
                size[tree] = sum(f.stat().st_size for f in root.glob("*/steps/*.parquet"))
                shutil.rmtree(root)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    base = statistics.median(cpu[trees[0]])
    print(f"racelog {' '.join(command)}: CPU s of the process tree, medians of {args.repeats}")
    for tree in trees:
        med = statistics.median(cpu[tree])
        print(f"{str(tree):<40} {med:7.2f} s  ratio {med / base:5.2f}  steps {size[tree]:,} B")


if __name__ == "__main__":
    main()
