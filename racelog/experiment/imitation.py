"""The imitation run protocol (the learners: racelog.learners.imitation): LR, LDA, MLP
or DAgger on one of the paper's expert data sets (made on the fly or given), every
snapshot scored on the validation seed, the best one evaluated; and `racelog dataset`."""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from racelog.agents.evaluation import EvalOptions, pick_best
from racelog.agents.policy import Agent
from racelog.agents.saved import save_agent, save_linear
from racelog.configs import CAR_BYTES, fits_in_memory
from racelog.errors import RacelogError
from racelog.experiment.recording import (
    Config,
    RunResult,
    check_live,
    check_model,
    check_positive,
    eval_config,
    finish_run,
    live_view,
    run_configs,
)
from racelog.learners import datasets
from racelog.learners.configs import LEARNER_OPTIONS
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import (
    DEFAULT_SPEED_BOUND,
)
from racelog.model.track import Track, load_map
from racelog.progress import progress_bar
from racelog.store.recorder import Recorder

IMITATION_LEARNERS = ("lr", "lda", "mlp", "dagger")


@dataclass
class DatasetResult:
    """An expert data set written to ``path`` (with its ``.json`` sidecar)."""

    path: Path
    recipe: str
    map: str
    counts: dict[str, int]
    seconds: float

    def text(self) -> str:
        c = self.counts
        unique = f", {c['not_unique_skipped']:,} not unique" if c["not_unique_skipped"] else ""
        return (
            f"wrote {c['rows']:,} rows of {self.recipe} on {self.map} to {self.path} in "
            f"{self.seconds:.1f} s (sampled {c['sampled']:,}, left out "
            f"{c['unsolvable_skipped']:,} with no path to the goal{unique})"
        )


def make_dataset(
    recipe: str,
    *,
    map: str = "barto-big",
    size: int = 100_000,
    seed: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    root: str | Path = "recordings",
    out: str | Path | None = None,
    velocities: str = "reachable",
) -> DatasetResult:
    """One of the paper's expert data sets (Table 2) as Parquet plus a JSON sidecar, by
    default under ``root/datasets/``. ``velocities`` ("reachable" or "start"): how the RV
    recipes sample states (see ``racelog.learners.datasets``)."""
    parsed = datasets.parse_recipe(recipe, velocities)
    check_size(size)
    track = load_map(map)
    check_model(track, speed_bound, noise)
    path = (
        Path(out)
        if out
        else datasets.default_path(Path(root), track, parsed.name, size, seed, parsed.velocities)
    )
    if path.suffix != ".parquet" or path.is_dir():
        raise RacelogError(
            f"--out {path} is not a .parquet file name (a .json sidecar goes beside it)"
        )
    t0 = time.perf_counter()
    counts = datasets.make(track, parsed, size, seed, path, speed_bound, noise)
    return DatasetResult(path, parsed.name, track.name, counts, time.perf_counter() - t0)


def check_size(size: int) -> None:
    """A data set's rows: positive, and within this machine's memory."""
    check_positive("size", size)
    fits_in_memory("size", size, CAR_BYTES, "the data set's rows")


def _dataset(
    spec: str, track: Track, size: int, seed: int, speed_bound, noise, root, notes, velocities
):
    """A data set file, or a recipe name generated on the fly (once) under ROOT/datasets."""
    path = Path(spec)
    if not spec.strip() or path.is_dir():
        raise RacelogError(
            f"unknown data set {spec!r}: give a file or a recipe ({', '.join(datasets.RECIPES)})"
        )
    if not path.exists() and spec.upper() in datasets.RECIPES:
        recipe = datasets.parse_recipe(spec, velocities)
        path = datasets.default_path(Path(root), track, recipe.name, size, seed, recipe.velocities)
        if not path.is_file() or _sampled_otherwise(path, recipe):
            datasets.make(track, recipe, size, seed, path, speed_bound, noise)
            notes.append(f"generated data set {path}")
    elif not path.exists():
        raise RacelogError(
            f"unknown data set {spec!r}: give a file or a recipe ({', '.join(datasets.RECIPES)})"
        )
    return datasets.load(path, track)


def _refuse_others(learner: str, **given: int | None) -> None:
    """One line for an option the learner has no use for (it would be recorded, and do
    nothing)."""
    for option, value in given.items():
        if value is not None and option not in LEARNER_OPTIONS[learner]:
            users = [k for k, v in LEARNER_OPTIONS.items() if option in v]
            flag = "--" + option.replace("_", "-")
            raise RacelogError(
                f"{learner} has no {flag} (it is an option of {' and '.join(users)})"
            )


def _sampled_otherwise(path: Path, recipe: datasets.Recipe) -> bool:
    """A data set file under the recipe's default name that was sampled another way (its
    sidecar names another velocity law): made anew rather than reused."""
    try:
        meta = datasets.read_sidecar(path)
        return datasets.recipe_of(meta).velocities != recipe.velocities
    except RacelogError:
        return False  # datasets.load says what is wrong with it


def record_imitation(
    learner: str,
    dataset: str | Path,
    *,
    map: str = "barto-big",
    size: int = 100_000,
    velocities: str = "reachable",
    epochs: int | None = None,
    iterations: int | None = None,
    dagger_states: int | None = None,
    val_episodes: int | None = None,
    seed: int | None = None,
    settings: str | Sequence[str] | None = None,
    eval_episodes: int | None = None,
    replays: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    root: str | Path = "recordings",
    name: str | None = None,
    tags: dict[str, str] | None = None,
    config: Config = None,
    config_file: str | Path | None = None,
    live: bool | str = False,
    progress: bool = True,
) -> RunResult:
    """Train an imitation learner (lr, lda, mlp, dagger) on an expert data set (a file or a
    recipe, generated with ``velocities`` sampling), record it, pick its best snapshot on
    the validation seed, evaluate it.

    Every ``BCConfig``, ``DAggerConfig``, ``LinearConfig`` and ``EvalOptions`` field is
    settable as in ``record_dqn`` (keys ``bc.*``, ``dagger.*``, ``linear.*``, ``eval.*``;
    a bare key names the learner's own section)."""
    from racelog.learners.configs import BCConfig, DAggerConfig, LinearConfig

    if learner not in IMITATION_LEARNERS:
        raise RacelogError(f"unknown learner {learner!r}: use {', '.join(IMITATION_LEARNERS)}")
    _refuse_others(learner, epochs=epochs, iterations=iterations, dagger_states=dagger_states)
    own = {"lr": "linear", "lda": "linear", "mlp": "bc", "dagger": "dagger"}[learner]
    kinds = {"bc": BCConfig, "dagger": DAggerConfig, "linear": LinearConfig, "eval": EvalOptions}
    sections_of = {own: kinds[own]} | {k: v for k, v in kinds.items() if k != own}
    given = {
        "bc.epochs": epochs,
        "bc.seed": seed,
        "dagger.iterations": iterations,
        "dagger.states_per_iteration": dagger_states,
        "eval.validation_episodes": val_episodes,
        "eval.episodes": eval_episodes,
        "eval.settings": settings,
    }
    sections, sources = run_configs(sections_of, given, config, config_file)
    bc_cfg, dagger_cfg, opts = sections["bc"], sections["dagger"], sections["eval"]
    seed = bc_cfg.seed
    for flag, value in (
        ("eval.validation_episodes", opts.validation_episodes),
        ("bc.epochs", bc_cfg.epochs),
        ("dagger.iterations", dagger_cfg.iterations),
        ("dagger.states_per_iteration", dagger_cfg.states_per_iteration),
    ):
        check_positive(flag, value)
    check_size(size)
    track = load_map(map)
    check_model(track, speed_bound, noise)
    eval_cfg = eval_config(opts, seed, speed_bound, noise, zero=True)
    check_positive("replays", replays, allow_zero=True)
    eval_episodes = opts.episodes
    notes: list[str] = []
    data = _dataset(str(dataset), track, size, seed, speed_bound, noise, root, notes, velocities)
    val_cfg = eval_cfg.validation(opts.validation_episodes)
    run_config = {
        "map": track.name,
        "learner": learner,
        "dataset": str(data.path),
        "dataset_meta": data.meta,
        "bc": bc_cfg.as_dict(),
        "dagger": asdict(dagger_cfg) if learner == "dagger" else None,
        "linear": asdict(sections["linear"]) if learner in ("lr", "lda") else None,
        "validation": {"episodes": opts.validation_episodes, "seed": val_cfg.seed},
        "eval": {"settings": list(eval_cfg.settings), "episodes": eval_episodes},
    }
    check_live(live)
    import torch  # the input is checked: the learners load

    from racelog.agents.networks import net_policy
    from racelog.learners.imitation import BCTrainer, DAggerTrainer, train_linear

    torch.set_num_threads(1)
    recorder = Recorder(root, learner, run_config, seed, track, name=name, tags=tags)
    with recorder as rec, live_view(rec, track, live):
        rec.note(config_sources=sources)
        result = RunResult(rec.run_id, rec.path, learner, notes=notes)
        agents_dir = rec.path / "agents"
        meta = {"run_id": rec.run_id, "learner": learner, "dataset": data.meta.get("recipe")}
        snapshots: list[Agent] = []

        def snapshot(snap: str, net) -> None:
            save_agent(agents_dir / snap, net, track, name=snap, **meta)
            snapshots.append(Agent(snap, net_policy(net, track)))  # arrays as they are now

        if learner in ("lr", "lda"):
            lin = train_linear(
                learner, data.features, data.actions, seed, **asdict(sections["linear"])
            )
            save_linear(agents_dir / "final", lin, track, name="final", **meta)
            agree = float(np.mean(lin.act(data.features, None, 0) == data.actions))
            rec.metrics(learner, 0, train_agreement=agree)
            snapshots.append(Agent("final", lin.act))
        else:
            bc = BCTrainer(track, bc_cfg)
            with _Bars(learner, progress) as bars:
                if learner == "mlp":
                    bc.train(data.features, data.actions, rec, learner, snapshot, bars.update)
                else:
                    recipe = datasets.recipe_of(data.meta)
                    dagger = DAggerTrainer(track, bc, dagger_cfg, recipe, speed_bound, noise, seed)
                    dagger.train(data.features, data.actions, rec, learner, snapshot, bars.update)
        chosen = pick_best(track, snapshots, val_cfg)
        best, scores = chosen.best, chosen.scores
        for suffix in (".pt", ".npz", ".json"):
            src = agents_dir / f"{best}{suffix}"
            if src.is_file():
                shutil.copyfile(src, agents_dir / f"best{suffix}")
        result.selection = {
            "chosen": best,
            "by": "mean goal rate over the settings on the validation seed",
            "validation_goal_rate": scores,
            "validation_goal_rates": chosen.per_setting,
        }
        rec.note(selection=result.selection)
        _record_scores(rec, learner, scores)
        if len(scores) > 1:
            notes.append(f"best snapshot on validation: {best} (mean goal rate {scores[best]:.4f})")
        finish_run(rec, track, result, ["best"], eval_cfg, eval_episodes, replays, progress)
    return result


def _record_scores(rec: Recorder, learner: str, scores: dict[str, float]) -> None:
    """Each snapshot's validation score as a metric: val_goal_rate at its epoch (0 for a
    linear model), val_goal_rate_iteration at its DAgger iteration."""
    for snap, score in scores.items():
        kind, _, number = snap.partition("-")
        metric = "val_goal_rate_iteration" if kind == "iter" else "val_goal_rate"
        rec.metrics(learner, int(number) if number.isdigit() else 0, **{metric: score})


class _Bars:
    """One progress bar per stage of an imitation learner (pre-training, iterations)."""

    NAMES = {("dagger", "epoch"): "dagger pre-train", ("dagger", "iteration"): "dagger"}

    def __init__(self, learner: str, enabled: bool):
        self.learner, self.enabled, self.bars = learner, enabled, {}

    def update(self, stage: str, done: int, total: int, info: dict) -> None:
        bar = self.bars.get(stage)
        if bar is None:
            for other in self.bars.values():
                other.close()
            desc = self.NAMES.get((self.learner, stage), self.learner)
            bar = self.bars[stage] = progress_bar(
                total, desc, stage[:5] if stage == "epoch" else "iter", self.enabled
            )
        bar.update(done - bar.n)
        bar.set_postfix(info, refresh=False)

    def __enter__(self) -> _Bars:
        return self

    def __exit__(self, *exc) -> None:
        for bar in self.bars.values():
            bar.close()
