"""Which CPU code paths change racelog's numbers: the same seeded training under each
choice of kernels, compared bit for bit.

Each variant runs in a fresh process with its environment: ATen's CPU capability
(``ATEN_CPU_CAPABILITY``: avx512, avx2, default), MKL's instruction set and its
conditional numerical reproducibility (``MKL_ENABLE_INSTRUCTIONS``, ``MKL_CBWR``),
oneDNN's ISA cap (``ONEDNN_MAX_CPU_ISA``). In each: the imitation MLP, 3 epochs on
20,000 rows of RS-RV-E (barto-big, seed 0), and DQN, 300 episodes on barto-small;
prints a digest of the trained weights and the seconds each took. Equal digests:
the variant's kernels give the same numbers.

    .venv/bin/python benchmarks/repeatability.py
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time

VARIANTS = {
    "as found": {},
    "aten avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "aten default": {"ATEN_CPU_CAPABILITY": "default"},
    "mkl avx2": {"MKL_ENABLE_INSTRUCTIONS": "AVX2"},
    "mkl cbwr avx2": {"MKL_CBWR": "AVX2"},
    "mkl cbwr compatible": {"MKL_CBWR": "COMPATIBLE"},
    "mkl cbwr avx512": {"MKL_CBWR": "AVX512"},
    "mkl avx512": {"MKL_ENABLE_INSTRUCTIONS": "AVX512"},
    "mkl cbwr sse4_2": {"MKL_CBWR": "SSE4_2"},
    "onednn avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    "aten avx2 + mkl cbwr avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2"},
}


def digest(state: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(state[k].detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def child() -> None:
    import torch

    from racelog.learners import datasets
    from racelog.learners.dqn import DQNConfig, DQNTrainer
    from racelog.learners.imitation import BCConfig, BCTrainer
    from racelog.model.track import load_map

    torch.set_num_threads(1)
    big = load_map("barto-big")
    cols, _ = datasets.generate(big, datasets.parse_recipe("RS-RV-E"), 20_000, seed=0)
    data_x = datasets.np.stack([cols[c] for c in datasets.FEATURE_NAMES], 1).astype("float32")
    t0 = time.perf_counter()
    bc = BCTrainer(big, BCConfig(epochs=3))
    for _ in range(3):
        bc.epoch(data_x, cols["action"].astype("int64"))
    bc_secs = time.perf_counter() - t0
    t0 = time.perf_counter()
    trainer = DQNTrainer(load_map("barto-small"), DQNConfig(episodes=300, mode="RS-N", seed=0))
    trainer.train()
    dqn_secs = time.perf_counter() - t0
    out = {
        "cpu": torch.backends.cpu.get_cpu_capability(),
        "mlp": digest(bc.net.state_dict()),
        "mlp_s": bc_secs,
        "dqn": digest(trainer.q.state_dict()),
        "dqn_s": dqn_secs,
    }
    print(json.dumps(out))


def main() -> None:
    if sys.argv[1:] == ["--child"]:
        child()
        return
    base = {k: v for k, v in os.environ.items() if not k.startswith(("MKL_", "ATEN_", "ONEDNN"))}
    print(f"{'variant':<28} {'ATen':<8} {'MLP digest':<17} {'s':>5}  {'DQN digest':<17} {'s':>5}")
    for name, extra in VARIANTS.items():
        p = subprocess.run(
            [sys.executable, __file__, "--child"],
            env=base | extra,
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(p.stdout.strip().splitlines()[-1])
        print(
            f"{name:<28} {r['cpu']:<8} {r['mlp']:<17} {r['mlp_s']:5.1f}  "
            f"{r['dqn']:<17} {r['dqn_s']:5.1f}"
        )


if __name__ == "__main__":
    main()
