"""Every file racelog reads is checked at the door: random JSON and random bytes given to
each reader end in a RacelogError naming the file (or are read), never another exception;
and the malformed files users met end in one line on the command line."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from racelog.agents.saved import read_meta
from racelog.errors import RacelogError
from racelog.learners import checkpoints, datasets
from racelog.store.runs import read_manifest
from racelog.store.studies import Study

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
KEYS = ["format", "kind", "map", "features", "run_id", "status", "counts", "config", "jobs"]
# objects with the fields the readers look at, holding anything
NEAR = st.fixed_dictionaries({}, optional={k: JSON for k in KEYS})
CONTENT = (
    JSON.map(lambda v: json.dumps(v).encode())
    | NEAR.map(lambda v: json.dumps(v).encode())
    | st.binary(max_size=64)
)
SLOW = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _study_reader(path: Path, content: bytes) -> None:
    folder = path / "studies" / "s"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "study.json").write_bytes(content)
    Study.load(path, "s")


def _sweep_reader(path: Path, content: bytes) -> None:
    folder = path / "sweeps" / "w"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sweep.json").write_bytes(content)
    Study.load(path, "w", folder="sweeps")


def _file_reader(read):
    def run(path: Path, content: bytes) -> None:
        target = path / "file.json"
        target.write_bytes(content)
        read(target)

    return run


def _sidecar_reader(path: Path, content: bytes) -> None:
    (path / "d.parquet.json").write_bytes(content)
    datasets.read_sidecar(path / "d.parquet")


def _checkpoint_reader(path: Path, content: bytes) -> None:
    (path / "ckpt.npz").write_bytes(content)
    checkpoints.read(path / "ckpt.npz")


READERS = {
    "agent json": _file_reader(read_meta),
    "run.json": _file_reader(read_manifest),
    "study.json": _study_reader,
    "sweep.json": _sweep_reader,
    "data set sidecar": _sidecar_reader,
    "checkpoint": _checkpoint_reader,
}


@pytest.mark.parametrize("reader", READERS.values(), ids=READERS.keys())
@SLOW
@given(content=CONTENT)
def test_a_reader_takes_anything_and_fails_only_with_one_named_line(tmp_path, reader, content):
    try:
        reader(tmp_path, content)
    except RacelogError as exc:
        message = str(exc)
        assert "\n" not in message and str(tmp_path) in message, message


def _checkpoint_arrays(**fields) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **fields)
    return buf.getvalue()


@SLOW
@given(meta=JSON, array=st.sampled_from([np.zeros(3), np.array(["a"]), np.arange(4)]))
def test_a_checkpoint_of_any_meta_is_read_or_refused_in_one_line(tmp_path, meta, array):
    content = _checkpoint_arrays(meta=np.array(json.dumps(meta)), online=array)
    try:
        _checkpoint_reader(tmp_path, content)
    except RacelogError as exc:
        assert str(tmp_path) in str(exc)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """An MLP and a linear agent, and a finished run, recorded by the command line."""
    from conftest import run_cli

    root = tmp_path_factory.mktemp("doors") / "R"
    for learner in ("mlp", "lr"):
        p = run_cli("record", learner, "--dataset", "RS-RV", "--size", "2000", "--set",
                    "bc.epochs=1" if learner == "mlp" else "linear.max_iter=50", "--map",
                    "barto-small", "--eval-episodes", "10", "--settings", "NS-ZV-D", "--root",
                    root, "--name", learner)  # fmt: skip
        assert p.returncode == 0, p.stderr
    return root


def _one_line(p, *parts):
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("racelog: error: "), p.stderr
    for part in parts:
        assert part in lines[0], lines[0]


AGENT_JSON_CASES = {
    "map null": (lambda j: {**j, "map": None}, "'map' must be"),
    "map a string": (lambda j: {**j, "map": "str"}, "'map' must be"),
    "a list": (lambda j: [j], "must be a JSON object, got list"),
    "binary": (lambda j: b"\x00\xff\xfe", "unreadable agent metadata"),
    "kind weird": (lambda j: {**j, "kind": "weird"}, "'kind' must be one of mlp, linear"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", AGENT_JSON_CASES, ids=AGENT_JSON_CASES)
def test_a_malformed_agent_file_is_one_line_and_nothing_is_recorded(saved, tmp_path, cli, case):
    mutate, message = AGENT_JSON_CASES[case]
    shutil.copy(saved / "mlp" / "agents" / "best.pt", tmp_path / "a.pt")
    meta = mutate(json.loads((saved / "mlp" / "agents" / "best.json").read_text()))
    (tmp_path / "a.json").write_bytes(
        meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    )
    p = cli("eval", "--agent", tmp_path / "a.pt", "--map", "barto-small", "--episodes", "5",
            "--root", tmp_path / "out")  # fmt: skip
    _one_line(p, str(tmp_path / "a.json"), message)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.slow
def test_a_linear_agent_with_a_string_array_is_one_line(saved, tmp_path, cli):
    with np.load(saved / "lr" / "agents" / "best.npz") as z:
        arrays = dict(z)
    arrays["coef"] = np.full(arrays["coef"].shape, "a")
    np.savez(tmp_path / "a.npz", **arrays)
    shutil.copy(saved / "lr" / "agents" / "best.json", tmp_path / "a.json")
    p = cli("eval", "--agent", tmp_path / "a.npz", "--map", "barto-small", "--root", tmp_path)
    _one_line(p, "agent array 'coef' holds <U1, not numbers")


@pytest.mark.slow
@pytest.mark.parametrize("command", ["show", "repair", "replay", "tag", "diff"])
def test_a_run_json_that_is_a_list_is_one_line_for_every_command(saved, tmp_path, cli, command):
    root = tmp_path / "R"
    shutil.copytree(saved / "lr", root / "bad")
    (root / "bad" / "run.json").write_text("[1, 2]")
    extra = {"tag": ["a=b"], "diff": ["bad"]}.get(command, [])
    p = cli(command, "bad", *extra, "--root", root)
    _one_line(p, "run.json: not a run manifest (a JSON list)")
    assert (root / "bad" / "run.json").read_text() == "[1, 2]"  # left as it was
    assert cli("rm", "bad", "--root", root).returncode == 0  # a corrupt run can be removed
    assert not (root / "bad").exists()
