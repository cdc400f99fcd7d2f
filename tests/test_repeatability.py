"""What one seed repeats (docs/repeatability.md): the same weights in a fresh process, and
with RACELOG_PORTABLE=1 other kernels, recorded in run.json."""

import json
import os
import subprocess
import sys

TRAIN = """
import hashlib, json, sys
import racelog, torch
from racelog.learners import datasets
from racelog.learners.imitation import BCConfig, BCTrainer
from racelog.model.features import FEATURE_NAMES
from racelog.model.track import load_map
from racelog.store.runs import versions
torch.set_num_threads(1)
track = load_map("barto-small")
cols, _ = datasets.generate(track, datasets.parse_recipe("RS-RV-E"), 3000, seed=0)
x = datasets.np.stack([cols[c] for c in FEATURE_NAMES], 1).astype("float32")
bc = BCTrainer(track, BCConfig(epochs=2))
for _ in range(2):
    bc.epoch(x, cols["action"].astype("int64"))
h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in bc.net.parameters()))
print(json.dumps({"digest": h.hexdigest(), "cpu": torch.backends.cpu.get_cpu_capability(),
                  "versions": versions()}))
"""


def _train(portable: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ATEN_", "MKL_CBWR"))}
    env.pop("RACELOG_PORTABLE", None)
    if portable:
        env["RACELOG_PORTABLE"] = "1"
    p = subprocess.run([sys.executable, "-c", TRAIN], env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_seed_repeats_in_a_fresh_process_and_portable_kernels_are_recorded():
    a, b = _train(False), _train(False)
    assert a["digest"] == b["digest"]
    p, q = _train(True), _train(True)
    assert p["digest"] == q["digest"] and p["cpu"] == "DEFAULT"
    assert p["versions"]["mkl_cbwr"] == "COMPATIBLE" and p["versions"]["racelog_portable"] == "1"
    assert a["versions"]["mkl_cbwr"] is None and a["versions"]["cpu_isa"]
    if a["cpu"] != "DEFAULT":  # vector kernels here: the portable ones compute otherwise
        assert p["digest"] != a["digest"]
