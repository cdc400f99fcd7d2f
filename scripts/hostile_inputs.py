"""Hostile inputs: commands a user or a script could type, each checked for a clear end.

Every trial runs one racelog command in a fresh process (60 s limit) against a scratch
root and classifies how it ended: `ok` (exit 0 where success is right), `error` (exit 2,
one line on stderr, no traceback), or a failure (traceback, hang, other exit, several
lines; a warning line before the error is allowed). Some trials prepare hostile files
first (a garbled run.json, a truncated Parquet part, a huge map, tampered agent files).
The named cases come first, then a matrix: every command that takes a value, given each
kind of bad value (negative, not a number, NaN, empty, out of range, malformed maps,
configs and SQL). Prints one line per trial and a summary.

    .venv/bin/python scripts/hostile_inputs.py [SUBSTRING]   # only trials whose name has it
    .venv/bin/python scripts/hostile_inputs.py door:         # the doors: ids, sizes, files, Ray
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RACELOG = [sys.executable, "-m", "racelog"]


def run(args: list[str], expect: str, timeout: float = 60.0) -> tuple[str, str]:
    """(verdict, detail) of one command; expect is 'ok' or 'error'."""
    t0 = time.monotonic()
    try:
        p = subprocess.run(
            [*RACELOG, *map(str, args)], capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return "HANG", f"no end within {timeout:.0f} s"
    secs = time.monotonic() - t0
    # a warning line (an unreadable part left out) may come before the error
    err = [ln for ln in p.stderr.strip().splitlines() if not ln.startswith("racelog: warning:")]
    last = err[-1] if err else ""
    if "Traceback" in p.stderr:
        return "TRACEBACK", last
    if expect == "error":
        if p.returncode == 2 and len(err) == 1:
            return "ok", f"exit 2 in {secs:.1f} s: {last}"
        return "WRONG", f"exit {p.returncode}, {len(err)} stderr lines: {' | '.join(err)}"
    if p.returncode == 0:
        return "ok", f"exit 0 in {secs:.1f} s"
    return "WRONG", f"exit {p.returncode}: {last}"


def trials(root: Path) -> list[tuple[str, list[str], str]]:
    """(name, arguments, expected end): the named cases, the doors, the holes, the matrix."""
    return [*named(root), *doors(root), *holes(root), *matrix(root)]


def holes(root: Path) -> list[tuple[str, list[str], str]]:
    """Waits without end, inputs counted twice or accepted wrong, tracebacks and misleading
    messages: a case of each class (files from ``prepare_holes``)."""
    ev = ["eval", "--map", "barto-small", "--episodes", "3", "--settings", "NS-ZV-D"]
    big = root.parent / "open300.track"
    big.write_text("dim: 300 300\n" + "\n".join(["g" * 300] + ["." * 300] * 298 + ["s" * 300]))
    return [
        ("hole: gs:// root that never answers", ["query", "success_rate", "--root",
                                                   "gs://racelog-no-such-bucket/x"], "error"),
        ("hole: eval into a file:// root", [*ev, "--agent", "random", "--root",
                                            f"file://{root}"], "error"),
        ("hole: runs over a file:// root", ["runs", "--root", f"file://{root}"], "error"),
        ("hole: exact on a 300x300 map", [*ev[:1], "--map", big, "--agent", "expert",
                                          "--episodes", "0", "--root", root], "error"),
        ("hole: map of a 300x300 map", ["map", big], "error"),
        ("hole: SMC on a 300x300 map", ["eval", "--map", big, "--agent", "random",
                                        "--precision", "0.3", "--confidence", "0.6",
                                        "--settings", "NS-ZV-D", "--root", root], "ok"),
        ("hole: onnx with 5 outputs", [*ev, "--agent", f"onnx:{root.parent / 'five.onnx'}",
                                       "--root", root], "error"),
        ("hole: onnx of NaN", [*ev, "--agent", f"onnx:{root.parent / 'nan.onnx'}", "--root",
                               root], "error"),
        ("hole: onnx: without a path", [*ev, "--agent", "onnx:", "--root", root], "error"),
        ("hole: onnx: of a folder", [*ev, "--agent", f"onnx:{root}", "--root", root], "error"),
        ("hole: rm trash", ["rm", "trash", "--root", root], "error"),
        ("hole: compact over an emptied part", ["compact", "--root", root], "ok"),
        ("hole: watch to a closed port", ["watch", "emptied", "--root", root, "--connect",
                                          "rerun+http://127.0.0.1:9/proxy"], "error"),
        ("hole: a copied run folder in runs", ["runs", "--root", root], "ok"),
        ("hole: precision and episodes both", [*ev, "--agent", "random", "--precision", "0.1",
                                               "--root", root], "error"),
        ("hole: --max-states 10", [*ev, "--agent", "expert", "--max-states", "10", "--root",
                                   root], "error"),
    ]  # fmt: skip


def prepare_holes(root: Path) -> None:
    """The files of ``holes``: ONNX models of a wrong shape and of NaN, a run with an
    emptied part, a run folder copied by hand."""
    import shutil

    import onnx
    from onnx import TensorProto, helper, numpy_helper

    for name, outputs, bias in (("five", 5, 0.0), ("nan", 9, float("nan"))):
        graph = helper.make_graph(
            [helper.make_node("Gemm", ["features", "w", "b"], ["values"], transB=1)], name,
            [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", 15])],
            [helper.make_tensor_value_info("values", TensorProto.FLOAT, ["n", outputs])],
            [numpy_helper.from_array(np.ones((outputs, 15), np.float32), "w"),
             numpy_helper.from_array(np.full(outputs, bias, np.float32), "b")],
        )  # fmt: skip
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        onnx.save(model, str(root.parent / f"{name}.onnx"))
    subprocess.run([*RACELOG, "eval", "--agent", "random", "--episodes", "3", "--map",
                    "barto-small", "--root", root, "--name", "emptied"], capture_output=True,
                   check=True)  # fmt: skip
    sorted((root / "emptied" / "episodes").glob("part-*.parquet"))[0].write_bytes(b"")
    shutil.copytree(root / "emptied", root / "emptied-copy")


def doors(root: Path) -> list[tuple[str, list[str], str]]:
    """Run ids that reach outside the root, sizes past their bounds, malformed files at
    the door, Ray addresses that do not answer (files from ``prepare_doors``)."""
    r = ["--root", root]
    victim = "../outside/victim"
    small = ["--map", "barto-small"]
    lots = str(10**20)
    grid = "learning_rate=" + ",".join(f"{k}e-6" for k in range(1, 1002))
    out = [
        ("tag a run outside the root", ["tag", victim, "owned=yes", *r], "error"),
        ("rm --purge a run outside the root", ["rm", victim, "--purge", *r], "error"),
        (
            "rm an absolute path",
            ["rm", str(root.parent / "outside" / "victim"), "--purge", *r],
            "error",
        ),
        ("rm '.'", ["rm", ".", *r], "error"),
        ("resume a run outside the root", ["record", "dqn", "--resume", victim, *r], "error"),
        ("replay a run outside the root", ["replay", victim, *r], "error"),
        (
            "an agent of a run outside the root",
            ["eval", "--agent", f"{victim}:best", *small, *r],
            "error",
        ),
        ("--episodes 1e20", ["record", "dqn", "--episodes", lots, *small, *r], "error"),
        ("--set episodes=1e20", ["record", "dqn", "--set", "episodes=1e20", *small, *r], "error"),
        (
            "eval --episodes 1e9",
            ["eval", "--agent", "expert", "--episodes", "1000000000", *r],
            "error",
        ),
        (
            "--set buffer_size=1e12",
            ["record", "dqn", "--set", "buffer_size=1000000000000", *r],
            "error",
        ),
        ("--config /dev/zero", ["record", "dqn", "--config", "/dev/zero", *r], "error"),
        ("sweep of 1,001 grid points", ["sweep", "dqn", "--grid", grid, *r], "error"),
        (
            "sweep grid key the sweep sets",
            ["sweep", "dqn", "--grid", "mode=RS-N,NS-D", *r],
            "error",
        ),
        (
            "sweep grid key twice",
            ["sweep", "--grid", "tau=0.1", "--grid", "dqn.tau=0.2", *r],
            "error",
        ),
        ("sweep grid value twice", ["sweep", "--grid", "tau=0.1,0.1", *r], "error"),
        ("dataset --size 1e20", ["dataset", "RS-RV", "--size", lots, *r], "error"),
        ("record sb3 --timesteps 1e12", ["record", "sb3", "--timesteps", str(10**12), *r], "error"),
        ("--seeds 0-100000", ["record", "dqn", "--seeds", "0-100000", *r], "error"),
    ]
    for case in ("mapnull", "mapstr", "list", "binary", "weird"):
        out.append((f"agent json: {case}", ["eval", "--agent", root / f"door-{case}.pt", *small,
                                            "--episodes", "5", *r], "error"))  # fmt: skip
    out.append(("linear agent with a string array",
                ["eval", "--agent", root / "door-str.npz", *small, *r], "error"))  # fmt: skip
    for command in (["show", "listrun"], ["repair", "listrun"], ["replay", "listrun"]):
        out.append((f"run.json a list: {command[0]}", [*command, *r], "error"))
    out.append(("study.json without config.map: resume", ["study", "--resume", "nomap", *r],
                "error"))  # fmt: skip
    out.append(("study.json without config.map: report",
                ["report", "nomap", "--out", root.parent / "rep", *r], "error"))  # fmt: skip
    for case in ("truncated", "tampered"):
        out.append((f"checkpoint {case}: resume", ["record", "dqn", "--resume", f"ck-{case}", *r],
                    "error"))  # fmt: skip
    sweep = ["sweep", "dqn", "--grid", "learning_rate=1e-3", "--episodes", "20", *small, *r]
    out.append(("ray address nobody listens on", [*sweep, "--backend", "ray", "--ray-address",
                                                  "127.0.0.1:1"], "error"))  # fmt: skip
    out.append(("ray address malformed", [*sweep, "--backend", "ray", "--ray-address", "x"],
                "error"))  # fmt: skip
    return [(f"door: {name}", args, expect) for name, args, expect in out]  # `door:` runs these


def named(root: Path) -> list[tuple[str, list[str], str]]:
    """The cases the first audit found, one by one."""
    ev = ["eval", "--agent", "expert", "--episodes", "5", "--map", "barto-small", "--root", root]
    dqn = ["record", "dqn", "--map", "barto-small", "--episodes", "20", "--root", root]
    big = root.parent / "big.track"
    big.write_text("dim: 4000 4000\n" + "\n".join(["s" + "." * 3998 + "g"] * 4000) + "\n")
    quote = root.parent / "it's"
    return [
        ("eval, a working baseline", [*ev, "--name", "base"], "ok"),
        ("seed -1", [*dqn, "--seed", "-1"], "error"),
        ("seed 2^64", [*dqn, "--seed", str(2**64)], "error"),
        ("num-envs 0", [*dqn, "--num-envs", "0"], "error"),
        ("explore_starts 1", [*dqn, "--set", "explore_starts=1"], "error"),
        ("explore_starts -0.5", [*dqn, "--set", "explore_starts=-0.5"], "error"),
        ("train_every 0 (would loop forever)", [*dqn, "--set", "train_every=0"], "error"),
        ("buffer_size 0", [*dqn, "--set", "buffer_size=0"], "error"),
        ("best_window 0", [*dqn, "--set", "best_window=0"], "error"),
        ("gamma 2", [*dqn, "--set", "gamma=2"], "error"),
        ("reward_goal nan", [*dqn, "--set", "reward_goal=nan"], "error"),
        (
            "mlp epochs 0",
            [
                "record",
                "mlp",
                "--dataset",
                "NS-ZV-T",
                "--map",
                "barto-small",
                "--set",
                "epochs=0",
                "--root",
                root,
            ],
            "error",
        ),  # fmt: skip
        (
            "study dqn.tau 0",
            ["study", "--scale", "smoke", "--root", root, "--set", "dqn.tau=0"],
            "error",
        ),  # fmt: skip
        ("num-envs -5", [*dqn, "--num-envs", "-5"], "error"),
        ("episodes 1e20", [*dqn[:-2], "--episodes", "1e20", "--root", root], "error"),
        ("settings ','", [*ev, "--settings", ","], "error"),
        ("unknown setting", [*ev, "--settings", "XX-YY-Z"], "error"),
        ("replays -1", [*ev, "--replays", "-1"], "error"),
        ("noise -1", [*ev, "--noise", "-1"], "error"),
        ("noise nan", [*ev, "--noise", "nan"], "error"),
        ("noise inf", [*ev, "--noise", "inf"], "error"),
        ("noise 2", [*ev, "--noise", "2"], "error"),
        ("speed-bound 0", [*ev, "--speed-bound", "0"], "error"),
        ("speed-bound 1000", [*ev, "--speed-bound", "1000"], "error"),
        ("name ''", [*ev, "--name", ""], "error"),
        ("name datasets", [*ev, "--name", "datasets"], "error"),
        ("name with a slash", [*ev, "--name", "a/b"], "error"),
        (
            "study name of 75 characters",
            [
                "study",
                "--scale",
                "smoke",
                "--map",
                "barto-small",
                "--root",
                root,
                "--name",
                "x" * 75,
            ],
            "error",
        ),
        (
            "study --jobs 1000",
            ["study", "--scale", "smoke", "--root", root, "--jobs", "1000"],
            "error",
        ),
        ("unknown agent", [*ev[:1], "--agent", "nobody", *ev[3:]], "error"),
        ("agent label with a slash", [*ev[:1], "--agent", "a/b=expert", *ev[3:]], "error"),
        ("agent of a missing run", [*ev[:1], "--agent", "nope:best", *ev[3:]], "error"),
        (
            "a 4000 x 4000 map",
            ["eval", "--agent", "expert", "--episodes", "5", "--map", big, "--root", root],
            "error",
        ),
        (
            "a missing map file",
            ["eval", "--agent", "expert", "--map", root / "none.track", "--root", root],
            "error",
        ),
        (
            "a root with a quote",
            [
                "eval",
                "--agent",
                "expert",
                "--episodes",
                "5",
                "--map",
                "barto-small",
                "--root",
                quote,
                "--name",
                "q",
                "--replays",
                "1",
            ],
            "ok",
        ),
        (
            "replay from a root with a quote",
            ["replay", "q", "--root", quote, "--limit", "1", "--out", quote / "out"],
            "ok",
        ),
        ("empty SQL", ["query", "", "--root", root], "error"),
        ("SQL ';'", ["query", ";", "--root", root], "error"),
        ("bad SQL", ["query", "SELEC 1", "--root", root], "error"),
        (
            "SQL reading /etc/passwd",
            ["query", "SELECT * FROM read_text('/etc/passwd')", "--root", root, "--run", "base"],
            "error",
        ),
        (
            "SQL COPY TO",
            ["query", "COPY (SELECT 1) TO '/tmp/racelog-x.csv'", "--root", root],
            "error",
        ),
        ("SQL ATTACH", ["query", "ATTACH '/tmp/racelog-x.db'", "--root", root], "error"),
        ("SQL INSTALL", ["query", "INSTALL httpfs", "--root", root], "error"),
        (
            "--where adding a statement",
            ["replay", "base", "--root", root, "--where", "1=1; DROP TABLE x", "--out", root / "w"],
            "error",
        ),
        (
            "--where reading a file",
            [
                "replay",
                "base",
                "--root",
                root,
                "--where",
                "(SELECT count(*) FROM read_text('/etc/passwd')) > 0",
                "--out",
                root / "w",
            ],
            "error",
        ),
        ("a run that does not exist", ["show", "nope", "--root", root], "error"),
        ("repair a run that does not exist", ["repair", "nope", "--root", root], "error"),
        ("runs over a root with a garbled run.json", ["runs", "--root", root], "ok"),
        ("success_rate over a truncated part", ["query", "success_rate", "--root", root], "ok"),
        (
            "success_rate of the run with the truncated part",
            ["query", "success_rate", "--root", root, "--run", "trunc"],
            "error",
        ),
        *(
            (f"agent file: {what}", [*ev[:1], "--agent", root / file, *ev[3:]], "error")
            for what, file in (
                ("sidecar without fields", "bad1.pt"),
                ("NaN weights", "bad2.pt"),
                ("npz with action -3", "bad3.npz"),
                ("200,000 hidden units", "bad4.pt"),
                ("input_scale 0", "bad5.pt"),
                ("a .pt whose pickle runs code", "bad6.pt"),
                ("a truncated .pt", "bad7.pt"),
            )
        ),
    ]


NOT_INTEGERS = ("-1", "abc", "1.5", "nan", "inf", "1e20", "")
NOT_PROBABILITIES = ("-0.1", "1", "1.5", "nan", "inf", "abc", "")
BAD_MAPS = {
    "empty": "",
    "no dim line": "s..g\n....\n",
    "dim of letters": "dim: a b\ns..g\n",
    "negative dim": "dim: -3 4\ns..g\n",
    "fewer rows than dim": "dim: 3 4\ns..g\n....\n",
    "more rows than dim": "dim: 1 4\ns..g\n....\n",
    "a short row": "dim: 2 4\ns..g\n..\n",
    "an unknown character": "dim: 2 4\ns..g\n.?..\n",
    "no start": "dim: 2 4\n...g\n....\n",
    "no goal": "dim: 2 4\ns...\n....\n",
    "a start walled in": "dim: 3 4\nxxxg\nxsx.\nxxx.\n",
    "binary bytes": "dim: 2 4\n\x00\xff\x00\xff\n",
}


def matrix(root: Path) -> list[tuple[str, list[str], str]]:
    """Every command that takes a value, given each kind of bad value."""
    small = ["--map", "barto-small", "--root", root]
    ev = ["eval", "--agent", "expert", "--episodes", "5", *small]
    dqn = ["record", "dqn", "--episodes", "20", "--eval-episodes", "5", *small]
    lr = ["record", "lr", "--dataset", "RS-RV", "--size", "500", "--eval-episodes", "5", *small]
    mlp = ["record", "mlp", "--dataset", "RS-RV", "--size", "500", "--eval-episodes", "5", *small]
    dagger = ["record", "dagger", "--eval-episodes", "5", *small]
    study = ["study", "--scale", "smoke", *small]
    sweep = ["sweep", "dqn", "--grid", "batch_size=32", "--episodes", "20", *small]
    data = ["dataset", "RS-RV", "--size", "100", *small]
    out: list[tuple[str, list[str], str]] = []

    def bad(what: str, base: list[str], option: str, values: tuple[str, ...]) -> None:
        out.extend((f"{what} {option} {v!r}", [*base, option, v], "error") for v in values)

    for what, base in (("eval", ev), ("record dqn", dqn), ("record lr", lr), ("dataset", data)):
        bad(what, base, "--seed", ("-1", "abc", "1.5", str(2**64), ""))
    for what, base, option in (
        ("eval", ev, "--episodes"),
        ("eval", ev, "--replays"),
        ("record dqn", dqn, "--episodes"),
        ("record dqn", dqn, "--num-envs"),
        ("record dqn", dqn, "--eval-episodes"),
        ("record dqn", dqn, "--replays"),
        ("record lr", lr, "--size"),
        ("record mlp", mlp, "--eval-episodes"),
        ("dataset", data, "--size"),
        ("sweep", sweep, "--episodes"),
        ("sweep", sweep, "--eval-episodes"),
        ("study", study, "--jobs"),
        ("sweep", sweep, "--jobs"),
        ("replay", ["replay", "base", "--root", root, "--out", root / "r"], "--limit"),
        ("replay", ["replay", "base", "--root", root, "--out", root / "r"], "--episode"),
        ("runs", ["runs", "--root", root], "--limit"),
    ):
        bad(what, base, option, NOT_INTEGERS)
    for what, base in (("eval", ev), ("record dqn", dqn), ("record dagger", dagger)):
        bad(what, base, "--noise", NOT_PROBABILITIES)
    for what, base in (("eval", ev), ("record dqn", dqn), ("dataset", data)):
        bad(what, base, "--speed-bound", ("0", "-2", "abc", "1000", "2.5"))
    for what, base in (("record dqn", dqn), ("study", study), ("sweep", sweep)):
        bad(what, base, "--seeds", ("", "a-b", "3-1", "0-99999", "1,,2", "-1"))
    for what, base in (("record dqn", dqn), ("eval", ev)):
        bad(what, base, "--settings", (",", "RS", "RS-ZV-X", "NS-ZV-D,NS-ZV-D,ZZ"))
    bad("record dqn", dqn, "--mode", ("", "XX-N", "NS", "ns-n x"))
    bad("sweep", sweep, "--mode", ("XX-N",))
    bad("study", study, "--scale", ("huge", ""))
    bad("study", study, "--skip", ("", "nope", ",", "dqn-NS-D,", "dataset-RS-RV", "dqn-NS-D " * 3))
    bad("record lr", lr[:2] + lr[4:], "--dataset", ("XX", "RS-RV-Q", ""))
    out.append(("dataset of an unknown recipe", ["dataset", "RS-RV-Q", *small], "error"))
    bad("sweep", sweep, "--metric", ("XX", "NS-ZV"))
    grids = ("batch_size", "=3", "nosuch=1", "batch_size=abc", "batch_size=", "gamma=2")
    bad("sweep", sweep[:2] + sweep[4:], "--grid", (*grids, "batch_size=0"))
    for what, base in (("record dqn", dqn), ("record mlp", mlp), ("eval", ev)):
        bad(what, base, "--set", ("nosuch=1", "novalue", "=1", "batch_size=abc"))
    bad("study", study, "--set", ("dqn.nosuch=1", "nosuch.lr=1", "dqn.batch_size=abc", "x"))
    for what, base in (("record dqn", dqn), ("eval", ev), ("study", study)):
        bad(what, base, "--config", (root / "missing.toml", root / "garbled.toml",
                                     root / "unknown.toml", root / "mistyped.toml"))  # fmt: skip
    for what, base in (("eval", ev), ("record dqn", dqn)):
        bad(what, base, "--tag", ("novalue", "=x", "a=b\nc"))
        bad(what, base, "--name", (".", "..", "-x", "a b", "x" * 300, "trash"))
    for what, base in (("record dqn", dqn), ("study", study)):
        bad(what, base, "--resume", ("nope", "", "../x"))
    for name, text in BAD_MAPS.items():
        path = root.parent / "maps" / (name.replace(" ", "-") + ".track")
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(text.encode("latin-1"))
        out.append((f"eval: a map with {name}", [*ev[:5], "--root", root, "--map", path], "error"))
        out.append((f"map: a map with {name}", ["map", path], "error"))
    out.append(("map of an unknown name", ["map", "nosuch"], "error"))
    for args in (
        ["runs", "--root", root, "--sort", "nosuch"],
        ["runs", "--root", root, "--since", "yesterday"],
        ["runs", "--root", root, "--since", "2026-13-45"],
        ["runs", "--root", root, "--tag", "novalue"],
        ["runs", "--root", root, "--kind", "nosuch"],
        ["runs", "--root", root, "--status", "nosuch"],
        ["runs", "--root", root, "--study", "nope"],
        ["runs", "--root", root / "missing"],
        ["show", "", "--root", root],
        ["show", "../base", "--root", root],
        ["diff", "base", "nope", "--root", root],
        ["tag", "nope", "a=b", "--root", root],
        ["tag", "base", "novalue", "--root", root],
        ["rm", "nope", "--root", root],
        ["repair", "", "--root", root],
        ["report", "nope", "--root", root, "--out", root / "rep"],
        ["report", "base", "--root", root, "--out", root / "rep"],
        ["watch", "nope", "--root", root],
        ["watch", "base", "--root", root, "--poll", "-1"],
        ["watch", "base", "--root", root, "--poll", "abc"],
        ["config", "nosuch"],
        ["config"],
        ["record", "nosuch"],
        ["nosuch"],
        ["replay", "nope", "--root", root],
        ["replay", "base", "--root", root, "--phase", "nosuch"],
        ["replay", "base", "--root", root, "--setting", "XX", "--out", root / "r"],
        ["replay", "base", "--root", root, "--agent", "nobody", "--out", root / "r"],
        ["replay", "base", "--root", root, "--where", "nosuch_column = 1", "--out", root / "r"],
        ["replay", "base", "--root", root, "--where", "", "--out", root / "r"],
        ["replay", "base", "--root", root, "--where", "1=1 --", "--out", root / "r"],
        ["replay", "base", "--root", root, "--where", "1=1) OR (1=1", "--out", root / "r"],
        [
            "replay",
            "base",
            "--root",
            root,
            "--episode",
            "0",
            "--episode",
            "1",
            "--out",
            root / "one.rrd",
        ],
        ["replay", "--training", "nope", "--root", root, "--out", root / "t.rrd"],
        ["replay", "--compare", "nope:best", "--root", root, "--out", root / "c.rrd"],
        ["replay", "--compare", "base:nobody", "--root", root, "--out", root / "c.rrd"],
        ["replay", "--compare", "=expert", "--root", root, "--out", root / "c.rrd"],
        ["query", "nosuch_query", "--root", root],
        ["query", "SELECT * FROM nosuch_table", "--root", root],
        ["query", "success_rate", "--root", root, "--run", "nope"],
        ["query", "success_rate", "--root", root, "--sweep", "nope"],
        ["query", "SELECT * FROM read_parquet('/etc/*')", "--root", root],
        ["query", "SELECT * FROM read_csv('/etc/passwd')", "--root", root],
        ["query", "SET enable_external_access = true", "--root", root],
        ["query", "LOAD httpfs", "--root", root],
        ["query", "PRAGMA disable_checkpoint_on_shutdown; SELECT 1", "--root", root],
        ["query", "SELECT * FROM glob('/etc/*')", "--root", root],
        ["dataset", "RS-RV", "--size", "100", *small, "--out", root / "missing" / "d.txt"],
        ["dataset", "RS-RV", "--size", "100", *small, "--out", root],
        ["eval", "--agent", root / "missing.pt", *ev[3:]],
        ["eval", "--agent", root / "bad1.json", *ev[3:]],
        ["eval", "--agent", "expert", "--agent", "expert", *ev[3:]],
        ["eval", "--agent", "base:best", *ev[3:]],
        ["eval", "--agent", "agentsrc:nobody", *ev[3:]],
        ["eval", "--agent", "", *ev[3:]],
        ["record", "dqn", "--resume", "base", "--root", root],
        ["record", "dagger", "--dataset", "RS-RV", "--set", "rounds=0", *small],
        ["record", "lda", "--dataset", "RS-RV", "--size", "1", *small],
        ["study", "--resume", "base", "--root", root],
        ["sweep", "dqn", "--resume", "nope", "--root", root],
        ["sweep", "nosuch", "--grid", "batch_size=32", *small],
    ):
        out.append((" ".join(map(str, args))[:60].replace(str(root), "ROOT"), args, "error"))
    out.append(("query: two SELECT statements (the last one's rows)",
                ["query", "SELECT 1; SELECT 2", "--root", root], "ok"))  # fmt: skip
    return out


RAN_CODE = "/tmp/racelog-hostile-ran-code"


class _Code:
    """Pickled as a call of os.system: a loader that runs it would create a file."""

    def __reduce__(self):
        import os

        return (os.system, (f"touch {RAN_CODE}",))


def prepare(root: Path) -> None:
    """Hostile files beside good runs: a garbled run.json, a truncated Parquet part, a
    folder without run.json, tampered copies of a saved agent."""
    for name in ("garbled", "trunc"):
        subprocess.run([*RACELOG, "eval", "--agent", "expert", "--episodes", "5", "--map",
                        "barto-small", "--root", root, "--name", name], capture_output=True,
                       check=True)  # fmt: skip
    (root / "garbled" / "run.json").write_text('{"run_id": "garbled", ')
    part = sorted((root / "trunc" / "episodes").glob("part-*.parquet"))[-1]
    part.write_bytes(part.read_bytes()[:100])
    (root / "orphan" / "episodes").mkdir(parents=True)
    subprocess.run([*RACELOG, "record", "dqn", "--map", "barto-small", "--episodes", "30",
                    "--eval-episodes", "5", "--root", root, "--name", "agentsrc"],
                   capture_output=True, check=True)  # fmt: skip
    src = root / "agentsrc" / "agents"
    for i, edit in ((1, "fields"), (2, "nan")):
        dst = root / f"bad{i}.pt"
        meta = json.loads((src / "best.json").read_text())
        if edit == "fields":
            meta = {"kind": meta.get("kind")}
            dst.write_bytes((src / "best.pt").read_bytes())
        else:
            import torch

            state = torch.load(src / "best.pt", weights_only=True)
            for v in state.values():
                v.fill_(float("nan"))
            torch.save(state, dst)
        dst.with_suffix(".json").write_text(json.dumps(meta))
    for i, edit in ((4, {"layers": [15, 200_000, 9]}), (5, {"input_scale": 0})):
        meta = json.loads((src / "best.json").read_text()) | edit
        (root / f"bad{i}.pt").write_bytes((src / "best.pt").read_bytes())
        (root / f"bad{i}.json").write_text(json.dumps(meta))
    meta = (src / "best.json").read_text()
    import torch

    state = torch.load(src / "best.pt", weights_only=True)
    state["net.0.weight"] = _Code()  # unpickling would call os.system
    torch.save(state, root / "bad6.pt")
    (root / "bad6.json").write_text(meta)
    whole = (src / "best.pt").read_bytes()
    (root / "bad7.pt").write_bytes(whole[: len(whole) // 2])
    (root / "bad7.json").write_text(meta)
    subprocess.run([*RACELOG, "record", "lr", "--dataset", "RS-RV", "--size", "2000", "--map",
                    "barto-small", "--eval-episodes", "5", "--root", root, "--name", "linsrc"],
                   capture_output=True, check=True)  # fmt: skip
    lin = next((root / "linsrc" / "agents").glob("*.npz"))
    with np.load(lin) as z:
        arrays = dict(z)
    arrays["classes"] = np.full_like(arrays["classes"], -3)
    np.savez(root / "bad3.npz", **arrays)
    (root / "bad3.json").write_text(lin.with_suffix(".json").read_text())
    (root / "garbled.toml").write_text("[dqn\nbatch_size = ")
    (root / "unknown.toml").write_text("nosuch = 1\n")
    (root / "mistyped.toml").write_text('batch_size = "many"\n')


def prepare_doors(root: Path) -> None:
    """The files of ``doors``: a victim run outside the root, malformed agent files,
    run.json and study.json, truncated and tampered checkpoints."""
    import shutil

    outside = root.parent / "outside"
    outside.mkdir(exist_ok=True)
    subprocess.run([*RACELOG, "eval", "--agent", "expert", "--episodes", "5", "--map",
                    "barto-small", "--root", outside, "--name", "victim"], capture_output=True,
                   check=True)  # fmt: skip
    src = root / "agentsrc" / "agents"
    meta = json.loads((src / "best.json").read_text())
    cases = {"mapnull": {**meta, "map": None}, "mapstr": {**meta, "map": "str"},
             "list": [meta], "weird": {**meta, "kind": "weird"}}  # fmt: skip
    for case, value in cases.items():
        (root / f"door-{case}.json").write_text(json.dumps(value))
    (root / "door-binary.json").write_bytes(b"\x00\xff\xfe binary")
    for case in (*cases, "binary"):
        shutil.copy(src / "best.pt", root / f"door-{case}.pt")
    lin = next((root / "linsrc" / "agents").glob("*.npz"))
    with np.load(lin) as z:
        arrays = dict(z)
    arrays["coef"] = np.full(arrays["coef"].shape, "a")
    np.savez(root / "door-str.npz", **arrays)
    shutil.copy(lin.with_suffix(".json"), root / "door-str.json")
    shutil.copytree(root / "agentsrc", root / "listrun")
    (root / "listrun" / "run.json").write_text("[1, 2]")
    subprocess.run([*RACELOG, "study", "--scale", "smoke", "--map", "barto-small", "--root",
                    root, "--name", "nomap", "--skip", "dqn-NS-D,dqn-NS-N,dqnx-NS-D,dqnx-NS-N"],
                   capture_output=True)  # fmt: skip
    study = root / "studies" / "nomap" / "study.json"
    manifest = json.loads(study.read_text())
    manifest["config"].pop("map", None)
    study.write_text(json.dumps(manifest))
    dqn = [*RACELOG, "record", "dqn", "--map", "barto-small", "--episodes", "3000", "--set",
           "checkpoint_every=500", "--eval-episodes", "5", "--root", root]  # fmt: skip
    proc = subprocess.Popen([*dqn, "--name", "ck-truncated"], stderr=subprocess.DEVNULL)
    folder = root / "ck-truncated" / "checkpoints"
    while not list(folder.glob("ckpt-*.npz")) and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.kill()
    proc.wait()
    shutil.copytree(root / "ck-truncated", root / "ck-tampered")
    ckpt = sorted(folder.glob("ckpt-*.npz"))[-1]
    whole = ckpt.read_bytes()
    ckpt.write_bytes(whole[: len(whole) // 3])
    tampered = sorted((root / "ck-tampered" / "checkpoints").glob("ckpt-*.npz"))[-1]
    with np.load(tampered) as z:
        arrays = dict(z)
    arrays["online"] = arrays["online"][:10]
    np.savez(tampered.with_suffix(""), **arrays)


def untouched_outside(root: Path, before: bytes) -> bool:
    """The victim run outside the root is as it was."""
    run = root.parent / "outside" / "victim" / "run.json"
    return run.is_file() and run.read_bytes() == before


def main() -> int:
    Path(RAN_CODE).unlink(missing_ok=True)
    only = sys.argv[1] if len(sys.argv) > 1 else ""  # a substring of the trials to run
    with tempfile.TemporaryDirectory(prefix="racelog-hostile-") as tmp:
        root = Path(tmp) / "root"
        prepare(root)
        prepare_doors(root)
        prepare_holes(root)
        before = (root.parent / "outside" / "victim" / "run.json").read_bytes()
        counts: dict[str, int] = {}
        for name, args, expect in trials(root):
            if only not in name:
                continue
            verdict, detail = run(args, expect)
            counts[verdict] = counts.get(verdict, 0) + 1
            print(f"{verdict:<9} {name:<48} {detail}"[:220], flush=True)
        if not untouched_outside(root, before):
            counts["outside touched"] = 1
            print("BAD       the run outside the root was changed or removed")
        if Path(RAN_CODE).exists():
            counts["code ran"] = 1
            print(f"BAD       a tampered agent file ran code: {RAN_CODE} exists")
        print(", ".join(f"{n} {v}" for v, n in sorted(counts.items())))
        return 0 if set(counts) == {"ok"} else 1


if __name__ == "__main__":
    os.environ.setdefault("HOME", tempfile.gettempdir())
    sys.exit(main())
