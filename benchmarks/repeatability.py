"""Which CPU code paths change racelog's numbers: the same seeded training under each
choice of kernels, compared bit for bit.

Each variant runs in a fresh process with its environment: ATen's CPU capability
(``ATEN_CPU_CAPABILITY``: avx512, avx2, default), MKL's instruction set and its
conditional numerical reproducibility (``MKL_ENABLE_INSTRUCTIONS``, ``MKL_CBWR``),
oneDNN's ISA cap (``ONEDNN_MAX_CPU_ISA``), OpenBLAS's kernel (``OPENBLAS_CORETYPE``,
numpy's matrix products), and ``PORTABLE``: kernels every x86-64 CPU has. In each: the
imitation MLP, 3 epochs on 20,000 rows of RS-RV-E (barto-big, seed 0), and DQN, 300
episodes on barto-small; prints a digest of the trained weights and the seconds each
took, and a digest of the MLP's evaluation (6 settings x 500 episodes, numpy
inference). Equal digests: the variant's kernels give the same numbers.

    .venv/bin/python benchmarks/repeatability.py
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time

# kernels that exist on every x86-64 CPU: ATen without vector code, MKL's compatible path
PORTABLE = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"}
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
    "openblas prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "openblas haswell": {"OPENBLAS_CORETYPE": "Haswell"},
    "portable": PORTABLE,
    "portable + aten avx2 cap": PORTABLE | {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    "portable + openblas prescott": PORTABLE | {"OPENBLAS_CORETYPE": "Prescott"},
    "portable + openblas haswell": PORTABLE | {"OPENBLAS_CORETYPE": "Haswell"},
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
    from racelog.agents.evaluation import EvalConfig, evaluate
    from racelog.agents.networks import net_policy
    from racelog.agents.policy import Agent

    runs = evaluate(big, [Agent("mlp", net_policy(bc.net, big))], EvalConfig(episodes=500))
    outcomes = b"".join(r["outcome"].tobytes() + r["steps"].tobytes() for r in runs.values())
    out = {
        "cpu": torch.backends.cpu.get_cpu_capability(),
        "mlp": digest(bc.net.state_dict()),
        "mlp_s": bc_secs,
        "dqn": digest(trainer.q.state_dict()),
        "dqn_s": dqn_secs,
        "eval": hashlib.sha256(outcomes).hexdigest()[:12],
    }
    print(json.dumps(out))


def main() -> None:
    if sys.argv[1:] == ["--child"]:
        child()
        return
    caps = ("MKL_", "ATEN_", "ONEDNN", "OPENBLAS_")
    base = {k: v for k, v in os.environ.items() if not k.startswith(caps)}
    head = f"{'variant':<30} {'ATen':<8} {'MLP digest':<17} {'s':>5}  {'DQN digest':<17} {'s':>5}"
    print(head + "  evaluation")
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
            f"{name:<30} {r['cpu']:<8} {r['mlp']:<17} {r['mlp_s']:5.1f}  "
            f"{r['dqn']:<17} {r['dqn_s']:5.1f}  {r['eval']}"
        )


if __name__ == "__main__":
    main()
