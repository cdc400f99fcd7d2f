"""Server time of `racelog ui`'s pages: the runs page over many runs (copies of one small
recorded run under new ids) and a run page and its curves for a long DQN training (a run
you give, e.g. `racelog record dqn --map barto-small --episodes 100000 --root R --name big`).
Each URL is fetched from a real server (uvicorn, as `racelog ui` runs it); the median of
the repeats after one warm-up request, and the baseline of the same request on a root of
one run beside it.

    .venv/bin/python benchmarks/bench_ui.py --runs 10000 --long R/big
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import racelog


def make_root(folder: Path, runs: int) -> Path:
    """A root of ``runs`` copies of one small evaluation run."""
    root = folder / f"runs-{runs}"
    racelog.evaluate(["expert"], map="barto-small", episodes=20, settings="NS-ZV-D",
                     root=root, name="r0", progress=False)  # fmt: skip
    src = root / "r0"
    for i in range(1, runs):
        dst = root / f"r{i}"
        shutil.copytree(src, dst)
        m = json.loads((dst / "run.json").read_text())
        m["run_id"] = dst.name
        (dst / "run.json").write_text(json.dumps(m))
    racelog.refresh_catalog(root, rebuild=True)
    return root


def serve(root: Path) -> tuple[subprocess.Popen, str]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "racelog", "ui", "--root", str(root), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        env=dict(os.environ, RACELOG_CACHE=str(root.parent / "cache")),
    )
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            urllib.request.urlopen(base + "/", timeout=60).close()
            return proc, base
        except OSError:
            time.sleep(0.1)
    raise SystemExit("the server did not start")


def timed(url: str, repeats: int) -> tuple[float, int]:
    urllib.request.urlopen(url, timeout=600).read()  # warm-up
    times, size = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        size = len(urllib.request.urlopen(url, timeout=600).read())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), size


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=10_000)
    p.add_argument("--long", type=Path, help="a recorded run folder with a long training")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="racelog-bench-ui-"))
    try:
        print(f"{'page':<36} {'runs':>7} {'median s':>9} {'bytes':>10} {'vs 1 run':>9}")
        for path in ("/", "/?sort=goal", "/?q=r99"):
            row = []
            for n in (1, args.runs):
                proc, base = serve(
                    make_root(work, n) if not (work / f"runs-{n}").exists() else work / f"runs-{n}"
                )
                try:
                    row.append(timed(base + path, args.repeats))
                finally:
                    proc.terminate()
                    proc.wait()
            (t1, _), (tn, size) = row
            print(f"{path:<36} {args.runs:>7} {tn:>9.3f} {size:>10,} {tn / t1:>8.1f}x")
        if args.long:
            run = args.long.name
            proc, base = serve(args.long.parent)
            try:
                for path in (f"/run/{run}", f"/api/curves?run={run}"):
                    t, size = timed(base + path, args.repeats)
                    print(f"{path:<36} {'':>7} {t:>9.3f} {size:>10,}")
            finally:
                proc.terminate()
                proc.wait()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
