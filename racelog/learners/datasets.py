"""The paper's expert data sets (Table 2), generated batched and labelled by the expert.

Recipes: RS-RV, NS-ZV-T, RS-ZV-T, RS-RV-T, RS-RV-E, RS-RV-U. The start part
(NS/RS, ZV/RV) says where states are sampled; T adds every state on the
expert's optimal trajectory to the goal, E adds every optimal action of the
sampled state (one row each), U keeps only states whose optimal action is
unique. Labels are the expert's (lowest-index optimal action, computed
through the exact oracle, which the tests cross-check against A*); states
with no path to the goal are left out and counted.

Sampling of the RV recipes (``velocities``): the paper samples "all positions on
the map and all possible velocities" ("this explores the whole state space
equally"). ``reachable`` (the default) samples uniformly over the map's state
space, defined as every state reachable from any start of any evaluation setting
(the exact oracle's closure: negative velocities included); ``start`` samples
with the RS-RV evaluation setting's start law (each velocity component in
{0..B-1}), as racelog did before. ZV recipes start at zero velocity either way.

A data set is a Parquet file (15 feature columns, ``action``, provenance
columns ``sample`` and ``t``) with a JSON sidecar ``FILE.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from racelog import __version__
from racelog.agents.policy import expert_policy
from racelog.agents.rollout import rollout
from racelog.configs import setting
from racelog.errors import RacelogError, WriteFailed
from racelog.model.features import FEATURE_NAMES, FeatureTable
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import MAX_STEPS, NOISE_PROB, Simulator
from racelog.model.planning import OPTIMAL, UNREACHABLE
from racelog.model.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.model.track import Track
from racelog.store.runs import folder_lock, remove_leftovers, temp_twin, write_atomic

RECIPES = ("RS-RV", "NS-ZV-T", "RS-ZV-T", "RS-RV-T", "RS-RV-E", "RS-RV-U")
VELOCITIES = ("reachable", "start")  # how the RV recipes sample velocities (module docstring)
FORMAT = "racelog-dataset-1"


@dataclass
class DatasetConfig:
    """How a study's data sets are sampled (key ``dataset.velocities``)."""

    velocities: str = setting(
        "reachable", "RV recipes: reachable (every reachable state, the paper) or start"
    )

    def check(self) -> None:
        if self.velocities not in VELOCITIES:
            raise RacelogError(
                f"dataset.velocities must be one of {', '.join(VELOCITIES)}, "
                f"got {self.velocities!r}"
            )


@dataclass(frozen=True)
class Recipe:
    name: str
    start: str  # e.g. RS-RV
    trajectory: bool  # T
    exhaustive: bool  # E
    unique: bool  # U
    velocities: str = "reachable"  # RV recipes: "reachable" (the paper) or "start"

    @property
    def sampling(self) -> str:
        """What the sampled states are, in words (the sidecar says it)."""
        if self.start == "NS-ZV":
            return "uniform over the start cells, zero velocity"
        if self.start == "RS-ZV":
            return "uniform over the non-wall, non-goal cells, zero velocity"
        if self.velocities == "start":
            return "the RS-RV start law: non-wall, non-goal cells, velocities in {0..B-1}^2"
        return "uniform over every state reachable from any start (the oracle's closure)"


def parse_recipe(name: str, velocities: str = "reachable") -> Recipe:
    key = name.upper()
    if key not in RECIPES:
        raise RacelogError(f"unknown data set recipe {name!r}: use one of {', '.join(RECIPES)}")
    if velocities not in VELOCITIES:
        raise RacelogError(
            f"unknown velocity sampling {velocities!r}: use one of {', '.join(VELOCITIES)}"
        )
    parts = key.split("-")
    opts = parts[2] if len(parts) == 3 else ""
    start = "-".join(parts[:2])
    velocities = velocities if start == "RS-RV" else "start"
    return Recipe(key, start, "T" in opts, "E" in opts, "U" in opts, velocities)


def sampler(track: Track, recipe: Recipe, speed_bound: int, noise_prob: float):
    """``sample(n, rng) -> (n, 4) states``: where the recipe's rows (and DAgger's
    rollouts on its data) start."""
    if recipe.velocities == "reachable":
        states = oracle_for(track, speed_bound, noise_prob).states

        def sample(n: int, rng: np.random.Generator) -> np.ndarray:
            return states[rng.integers(0, len(states), size=n)]

        return sample
    setting = parse_setting(f"{recipe.start}-D", speed_bound, noise_prob)
    return lambda n, rng: setting.sample(track, n, rng)


def generate(
    track: Track,
    recipe: Recipe,
    size: int,
    seed: int,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise_prob: float = NOISE_PROB,
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """``size`` rows of a recipe; returns (columns, counts)."""
    if size < 1:
        raise RacelogError(f"--size must be positive, got {size}")
    oracle = oracle_for(track, speed_bound, noise_prob)
    sample = sampler(track, recipe, speed_bound, noise_prob)
    sim, rng = simulator_for(track, speed_bound, noise_prob), np.random.default_rng(seed)
    counts = {"sampled": 0, "unsolvable_skipped": 0, "not_unique_skipped": 0}
    chunks, rows, sample_id = [], 0, 0
    while rows < size:
        batch = max(256, min(8192, 2 * (size - rows)))
        states = sample(batch, rng)
        idx = oracle.lookup(states)
        counts["sampled"] += batch
        solvable = oracle.steps[idx] < UNREACHABLE
        counts["unsolvable_skipped"] += int((~solvable).sum())
        states, idx = states[solvable], idx[solvable]
        ids = sample_id + np.arange(len(states))
        sample_id += batch
        optimal = oracle.classes[idx] == OPTIMAL
        if recipe.unique:
            unique = optimal.sum(axis=1) == 1
            counts["not_unique_skipped"] += int((~unique).sum())
            states, ids, optimal = states[unique], ids[unique], optimal[unique]
        if recipe.exhaustive:
            s_rep, a = np.nonzero(optimal)
            chunk = (states[s_rep], a, ids[s_rep], np.zeros(len(a), dtype=np.int64))
        elif recipe.trajectory:
            chunk = _trajectories(sim, oracle, states, ids)
        else:
            chunk = (states, oracle.expert_actions(states), ids, np.zeros(len(states), np.int64))
        chunks.append(chunk)
        rows += len(chunk[1])
    st = np.concatenate([c[0] for c in chunks])[:size]
    cols = {
        name: col
        for name, col in zip(FEATURE_NAMES, FeatureTable(track).of_states(st).T, strict=True)
    }
    cols["action"] = np.concatenate([c[1] for c in chunks])[:size].astype(np.int8)
    cols["sample"] = np.concatenate([c[2] for c in chunks])[:size].astype(np.int64)
    cols["t"] = np.concatenate([c[3] for c in chunks])[:size].astype(np.int32)
    counts["rows"] = size
    return cols, counts


def _trajectories(sim: Simulator, oracle, states: np.ndarray, ids: np.ndarray):
    """Every state on the expert's trajectory from each state to the goal, batched."""
    run = rollout(sim, None, expert_policy(oracle), states, MAX_STEPS, episode_ids=ids, keep=True)
    tr = run.trajectory
    # Order rows sample by sample, so a size cut keeps whole trajectories first.
    order = np.lexsort((tr.t, tr.episode))
    return tr.states[order], tr.actions[order], tr.episode[order], tr.t[order]


def make(
    track: Track,
    recipe: Recipe,
    size: int,
    seed: int,
    out: Path,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise_prob: float = NOISE_PROB,
) -> dict[str, int]:
    """Generate a recipe's rows and write them to ``out`` with their sidecar; the counts."""
    cols, counts = generate(track, recipe, size, seed, speed_bound, noise_prob)
    meta = {
        "recipe": recipe.name,
        "velocities": recipe.velocities,
        "sampling": recipe.sampling,
        "map": {"name": track.name, "sha256": track.sha256},
        "seed": seed,
        "size": size,
        "speed_bound": speed_bound,
        "counts": counts,
    }
    write(out, cols, meta)
    return counts


def write(path: Path, cols: dict[str, np.ndarray], meta: dict) -> Path:
    """The Parquet file and its JSON sidecar, each written whole under a temporary name;
    the two renames hold the folder's lock, so writers racing for one name leave one
    writer's pair, never one's table beside the other's sidecar."""
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(path.parent)
    tmp = temp_twin(path)
    try:
        pq.write_table(pa.table(cols), tmp, compression="zstd")
        side = json.dumps({"format": FORMAT, "racelog": __version__, **meta}, indent=2).encode()
        with folder_lock(path.parent):
            write_atomic(sidecar(path), side)
            tmp.replace(path)
    except OSError as exc:  # pyarrow's errors name no file
        reason = str(exc).rpartition("] ")[2]  # "Error writing ... [errno 28] No space left"
        raise WriteFailed(f"cannot write the data set {path}: {reason}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def read_sidecar(path: Path) -> dict:
    """A data set's sidecar (PATH.json), checked: one line naming the file and the field."""
    side = sidecar(path)
    try:
        meta = json.loads(side.read_bytes()[: 1 << 20].decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise RacelogError(f"{path}: not a racelog data set (no readable {side.name})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RacelogError(f"{path}: not a racelog data set ({side.name} has no format {FORMAT})")
    trained_on = meta.get("map")
    if not (
        isinstance(trained_on, dict)
        and all(isinstance(trained_on.get(k), str) for k in ("name", "sha256"))
    ):
        raise RacelogError(f'{side}: \'map\' must be {{"name": ..., "sha256": ...}}')
    for field in ("recipe", "velocities"):
        if field in meta and not isinstance(meta[field], str):
            raise RacelogError(f"{side}: {field!r} must be a string, got {meta[field]!r}"[:300])
    return meta


def default_path(
    root: Path, track: Track, recipe: str, size: int, seed: int, velocities: str = "reachable"
) -> Path:
    """ROOT/datasets/MAP-RECIPE-SIZE-sSEED.parquet; ``-vstart`` marks the start-law
    sampling of an RV recipe."""
    tail = "-vstart" if velocities == "start" and "-RV" in recipe.upper() else ""
    return Path(root) / "datasets" / f"{track.name}-{recipe}{tail}-{size}-s{seed}.parquet"


def recipe_of(meta: dict) -> Recipe:
    """A data set's recipe from its sidecar (a sidecar without ``velocities`` names a
    data set sampled with the start law)."""
    return parse_recipe(meta.get("recipe", "RS-RV"), meta.get("velocities", "start"))


@dataclass
class Dataset:
    path: Path
    meta: dict
    features: np.ndarray  # (n, 15) float32
    actions: np.ndarray  # (n,) int64


def load(path: Path, track: Track) -> Dataset:
    """Read a data set; one clear error if it is not a racelog data set or for another map."""
    if not path.is_file():
        raise RacelogError(f"{path}: no such data set file")
    meta = read_sidecar(path)
    if meta["map"]["sha256"] != track.sha256:
        raise RacelogError(
            f"{path}: data set made on map {meta['map']['name']!r}, not {track.name!r}"
        )
    try:
        table = pq.read_table(path, columns=[*FEATURE_NAMES, "action"])
    except (pa.ArrowInvalid, OSError, KeyError) as exc:
        raise RacelogError(f"{path}: not a racelog data set ({str(exc).splitlines()[0]})") from None
    feats = np.stack([table[c].to_numpy() for c in FEATURE_NAMES], axis=1).astype(np.float32)
    return Dataset(path, meta, feats, table["action"].to_numpy().astype(np.int64))
