"""How fast each long racelog command ends on SIGTERM (and SIGINT), and what it leaves.

Each command starts in its own process, runs until it is busy (its run folder or first
file exists, or a fixed wait), gets the signal, and is timed to its exit. Prints, per
command, the seconds from the signal to the exit (median of REPEATS), the exit code and
the status its run was left in.

    .venv/bin/python benchmarks/signal_latency.py --repeats 3
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RACELOG = [sys.executable, "-m", "racelog"]


def commands(root: Path, eval_run: str) -> dict[str, tuple[list[str], str | None]]:
    """name -> (arguments, a file under root whose existence means busy, or None)."""
    return {
        "record dqn": (["record", "dqn", "--map", "barto-small", "--episodes", "100000",
                        "--name", "dqn"], "dqn/steps/part-000001.parquet"),
        "record mlp": (["record", "mlp", "--dataset", "RS-RV", "--name", "mlp"], "mlp/run.json"),
        "record dagger": (["record", "dagger", "--dataset", "RS-RV", "--name", "dagger"],
                          "dagger/run.json"),
        "eval": (["eval", "--agent", "expert", "--agent", "random", "--episodes", "200000",
                  "--name", "ev"], "ev/run.json"),
        "dataset": (["dataset", "RS-RV-T", "--size", "3000000", "--out", str(root / "d.parquet")],
                    None),
        "replay": (["replay", eval_run, "--limit", "100000", "--out", str(root / "rrd")],
                   "rrd"),
        "query": (["query", "SELECT count(*) FROM steps a, steps b WHERE a.x + b.x = 7"], None),
        "study": (["study", "--scale", "smoke", "--map", "barto-small", "--name", "st"],
                  "studies/st/study.json"),
    }  # fmt: skip


def run_once(args: list[str], busy: str | None, root: Path, sig: int) -> tuple[float, int]:
    proc = subprocess.Popen([*RACELOG, *args, "--root", str(root)] if args[0] != "dataset"
                            else [*RACELOG, *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 120
    if busy is None:
        time.sleep(3.0)
    else:
        while not (root / busy).exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        time.sleep(1.0)  # well into its work
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:  # it ignored the signal: recorded as such, then killed
        proc.kill()
        proc.wait()
        return float("inf"), -9
    return time.monotonic() - t0, code


def status(root: Path, name: str) -> str:
    path = root / name / "run.json"
    return json.loads(path.read_text()).get("status", "?") if path.is_file() else "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--signal", choices=("TERM", "INT"), default="TERM")
    p.add_argument("--only", help="comma-separated command names")
    args = p.parse_args()
    sig = getattr(signal, f"SIG{args.signal}")
    print(
        f"SIG{args.signal}: seconds from the signal to the exit, median and worst of {args.repeats}"
    )
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        base = Path(tmp) / "base"
        subprocess.run([*RACELOG, "eval", "--agent", "expert", "--agent", "random",
                        "--episodes", "3000", "--name", "ev0", "--root", str(base)],
                       check=True, capture_output=True)  # fmt: skip
        for name, (cmd, busy) in commands(base, "ev0").items():
            if args.only and name not in args.only.split(","):
                continue
            times, codes, states = [], [], []
            for k in range(args.repeats):
                root = Path(tmp) / f"{name.replace(' ', '-')}-{k}"
                subprocess.run(["cp", "-r", str(base), str(root)], check=True)
                cmd_k = [c.replace(str(base), str(root)) for c in cmd]
                seconds, code = run_once(cmd_k, busy, root, sig)
                times.append(seconds)
                codes.append(code)
                run_name = {"record dqn": "dqn", "record mlp": "mlp", "record dagger": "dagger",
                            "eval": "ev", "replay": "ev0"}.get(name)  # fmt: skip
                states.append(status(root, run_name) if run_name else "-")
            med, worst = statistics.median(times), max(times)
            line = f"{name:14s} {med:6.2f} s  worst {worst:6.2f} s  exit {codes}  run {states}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
