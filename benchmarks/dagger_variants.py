"""DAgger's open choices side by side: a new network each round (the paper) or one warm
network, collection rollouts in the noisy or the deterministic model; every run recorded.

For each data set recipe, seed and variant one ``racelog record dagger`` run (no final
evaluation); prints the picked snapshot's validation goal rate per setting and its mean
(read from each run's run.json), and the wall time.

    .venv/bin/python benchmarks/dagger_variants.py --root recordings/dagger-variants --lanes 2
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from racelog.model.settings import EVAL_SETTINGS
from racelog.store.queries import format_table

VARIANTS = {
    "new-noisy": ["--set", "dagger.rollouts=noisy"],
    "new-det": ["--set", "dagger.rollouts=deterministic"],
    "warm-noisy": ["--set", "dagger.warm_start=true", "--set", "dagger.rollouts=noisy"],
    "warm-det": ["--set", "dagger.warm_start=true", "--set", "dagger.rollouts=deterministic"],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--root", default="recordings/dagger-variants")
    p.add_argument("--lanes", type=int, default=2)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--recipes", default="RS-RV,NS-ZV-T,RS-RV-E")
    p.add_argument("--seeds", default="0")
    p.add_argument("--variants", default=",".join(VARIANTS))
    args = p.parse_args()
    root = Path(args.root)
    jobs = [
        (recipe, int(seed), variant)
        for recipe in args.recipes.split(",")
        for seed in args.seeds.split(",")
        for variant in args.variants.split(",")
    ]

    def run(job):
        recipe, seed, variant = job
        name = f"dagger-{recipe}-s{seed}-{variant}"
        t0 = time.perf_counter()
        done = root / name / "run.json"
        if not done.is_file() or json.loads(done.read_text())["status"] != "finished":
            cmd = [sys.executable, "-m", "racelog.cli", "record", "dagger", "--dataset", recipe]
            cmd += ["--map", args.map, "--seed", str(seed), "--eval-episodes", "0"]
            cmd += ["--root", str(root), "--name", name, *VARIANTS[variant]]
            subprocess.run(cmd, capture_output=True, text=True, check=True)
        sel = json.loads((root / name / "run.json").read_text())["selection"]
        rates = sel["validation_goal_rates"][sel["chosen"]]
        row = (recipe, seed, variant, sel["chosen"], sel["validation_goal_rate"][sel["chosen"]])
        return (*row, *(rates[s] for s in EVAL_SETTINGS), time.perf_counter() - t0)

    with ThreadPoolExecutor(args.lanes) as pool:
        rows = list(pool.map(run, jobs))
    cols = ["recipe", "seed", "variant", "picked", "mean", *EVAL_SETTINGS, "seconds"]
    print(format_table(cols, rows))


if __name__ == "__main__":
    main()
