"""Settable configs: every field described, TOML and --set checked, precedence and sources."""

import dataclasses
import json
import tomllib

import pytest

from racelog import configs
from racelog.agents.evaluation import EvalOptions
from racelog.errors import RacelogError
from racelog.learners.configs import BCConfig, DAggerConfig, DQNConfig, LinearConfig
from racelog.learners.datasets import DatasetConfig

CONFIGS = (DQNConfig, BCConfig, DAggerConfig, LinearConfig, EvalOptions)


@pytest.mark.parametrize("cls", CONFIGS)
def test_every_field_has_a_description(cls):
    for f in dataclasses.fields(cls):
        assert len(f.metadata.get("help", "")) > 10, f"{cls.__name__}.{f.name}"


@pytest.mark.parametrize("learner", ["dqn", "mlp", "dagger", "lr", "lda", "eval", "study"])
def test_config_command_prints_the_defaults_as_toml(learner, cli):
    p = cli("config", learner)
    assert p.returncode == 0, p.stderr
    printed = tomllib.loads(p.stdout)
    classes = {"dqn": DQNConfig, "bc": BCConfig, "dagger": DAggerConfig}
    classes |= {"linear": LinearConfig, "eval": EvalOptions, "dataset": DatasetConfig}
    for section, values in printed.items():
        defaults = dataclasses.asdict(classes[section]())
        for key, value in values.items():
            assert value == (list(defaults[key]) if isinstance(value, list) else defaults[key])
    assert p.stdout.count("\n# ") >= sum(len(v) for v in printed.values()) - 1


def test_precedence_and_sources(tmp_path):
    sections = {"dqn": DQNConfig, "eval": EvalOptions}
    file = {"dqn.batch_size": 64, "dqn.tau": 0.01, "eval.max_steps": 300}
    settings = {"tau": "0.02", "eval.settings": "NS-ZV-D, RS-RV-N"}
    given = {"dqn.episodes": 7, "dqn.tau": 0.5, "dqn.seed": None}
    out, sources = configs.resolve(sections, given, file, settings)
    dqn, ev = out["dqn"], out["eval"]
    assert (dqn.batch_size, dqn.tau, dqn.episodes, dqn.seed) == (64, 0.5, 7, 0)
    assert ev.settings == ("NS-ZV-D", "RS-RV-N") and ev.max_steps == 300
    assert sources["dqn.batch_size"] == "file" and sources["dqn.tau"] == "flag"
    assert sources["dqn.seed"] == "default" and sources["eval.settings"] == "flag"
    assert set(sources) == {
        f"{s}.{f.name}" for s, c in sections.items() for f in dataclasses.fields(c)
    }


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"gamma": "1.5"}, "dqn.gamma must be in [0, 1], got 1.5"),
        ({"buffer_size": "0"}, "dqn.buffer_size must be positive, got 0"),
        ({"train_every": "0"}, "dqn.train_every must be positive, got 0"),  # would loop forever
        ({"best_window": "0"}, "dqn.best_window must be positive, got 0"),
        ({"tau": "0"}, "dqn.tau must be in (0, 1], got 0.0"),
        ({"eps_decay": "1.01"}, "dqn.eps_decay must be in (0, 1], got 1.01"),
        ({"learning_rate": "-1e-3"}, "dqn.learning_rate must be positive, got -0.001"),
        ({"explore_starts": "1"}, "dqn.explore_starts must be in [0, 1), got 1.0"),
        ({"reward_goal": "inf"}, "dqn.reward_goal must be a finite number, got inf"),
        ({"shaping_scale": "nan"}, "dqn.shaping_scale must be a finite number, got nan"),
        ({"max_idle": "0"}, "dqn.max_idle must be positive, got 0"),
        ({"learning_starts": "-1"}, "dqn.learning_starts must be >= 0, got -1"),
        ({"eval.episodes": "-1"}, "eval.episodes must be >= 0, got -1"),
        ({"eval.validation_episodes": "0"}, "eval.validation_episodes must be positive"),
    ],
)
def test_values_outside_their_range_are_one_clear_error(settings, message):
    with pytest.raises(RacelogError) as err:
        configs.resolve({"dqn": DQNConfig, "eval": EvalOptions}, settings=settings)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "section, settings, message",
    [
        (BCConfig, {"epochs": "0"}, "bc.epochs must be positive, got 0"),
        (BCConfig, {"batch_size": "-3"}, "bc.batch_size must be positive, got -3"),
        (DAggerConfig, {"states_per_iteration": "0"}, "dagger.states_per_iteration must be"),
        (DAggerConfig, {"iterations": "-1"}, "dagger.iterations must be >= 0, got -1"),
        (LinearConfig, {"max_iter": "0"}, "linear.max_iter must be positive, got 0"),
    ],
)
def test_imitation_values_outside_their_range_are_one_clear_error(section, settings, message):
    name = {BCConfig: "bc", DAggerConfig: "dagger", LinearConfig: "linear"}[section]
    with pytest.raises(RacelogError, match="^" + message.replace(".", "[.]").replace("(", "[(]")):
        configs.resolve({name: section}, settings=settings)


def test_the_defaults_are_in_range():
    for cls in (DQNConfig, EvalOptions, BCConfig, DAggerConfig, LinearConfig):
        cls().check()


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"nope": "1"}, "unknown config key 'nope': valid keys are dqn.mode, dqn.episodes"),
        ({"eval.nope": "1"}, "unknown config key 'eval.nope'"),
        ({"learning_rate": "fast"}, "dqn.learning_rate takes a number, got 'fast'"),
        ({"episodes": "1.5"}, "dqn.episodes takes an integer, got '1.5'"),
        ({"episodes": True}, "dqn.episodes takes an integer"),
        ({"max_idle": "none"}, None),
        ({"max_idle": "20"}, None),
    ],
)
def test_bad_keys_and_types_are_one_clear_error(settings, message):
    sections = {"dqn": DQNConfig, "eval": EvalOptions}
    if message is None:
        out, _ = configs.resolve(sections, settings=settings)
        assert out["dqn"].max_idle == (None if settings["max_idle"] == "none" else 20)
        return
    with pytest.raises(RacelogError) as err:
        configs.resolve(sections, settings=settings)
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--set", "nope=1"], "unknown config key 'nope': valid keys are"),
        (["--set", "batch_size=big"], "dqn.batch_size takes an integer, got 'big'"),
        (["--set", "batch_size"], "--set takes KEY=VALUE, got 'batch_size'"),
        (["--config", "missing.toml"], "missing.toml: no such config file"),
        (["--config", "BAD"], "not valid TOML"),
        (["--set", "eval.max_steps=0"], "eval.max_steps must be positive"),
        (["--seed", "-1"], "a seed is in [0, 2147483647], got -1"),
        (["--seed", str(2**64)], "a seed is in [0, 2147483647]"),
        (["--episodes", "1e20"], "argument --episodes: invalid int value: '1e20'"),
        (["--replays", "-1"], "a count is at least 0, got -1"),
        (["--name", ""], "argument --name: an empty value"),
        (["--name", "datasets"], "datasets, studies, sweeps, trash are folders of a root"),
    ],
)
def test_bad_config_on_the_command_line_is_one_line(tmp_path, args, message, cli):
    (tmp_path / "BAD").write_text("this is = = not toml")
    args = [str(tmp_path / a) if a == "BAD" else a for a in args]
    p = cli("record", "dqn", "--map", "barto-small", *args, "--root", tmp_path / "rec")
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert not (tmp_path / "rec").exists() or not any((tmp_path / "rec").iterdir())


LOTS = str(10**20)
HUGE_GRID = "learning_rate=" + ",".join(f"{k}e-6" for k in range(1, 1002))


@pytest.mark.parametrize(
    "args, message",
    [
        (["record", "dqn", "--episodes", LOTS], "dqn.episodes must be in [1, 1e+09]"),
        (["record", "dqn", "--set", "episodes=1e20"], "dqn.episodes must be in [1, 1e+09]"),
        (["record", "dqn", "--set", "buffer_size=1000000000000"], "for the replay buffer, more"),
        (["record", "dqn", "--set", "num_envs=1000000000000"], "for the episodes stepped"),
        (["record", "dqn", "--set", "batch_size=200000"], "larger than buffer_size 100,000"),
        (["record", "dqn", "--config", "/dev/zero"], "a config file is at most 1,048,576 bytes"),
        (["eval", "--agent", "expert", "--episodes", "1000000000"], "of this machine's"),
        (["record", "mlp", "--dataset", "RS-RV", "--size", LOTS], "for the data set's rows"),
        (["dataset", "RS-RV", "--size", LOTS], "for the data set's rows"),
        (["record", "mlp", "--dataset", "RS-RV", "--epochs", LOTS], "bc.epochs must be in"),
        (["record", "dagger", "--dataset", "RS-RV", "--iterations", LOTS], "iterations must be in"),
        (["record", "sb3", "--timesteps", LOTS], "sb3.timesteps must be in [1, 1e+11]"),
        (["sweep", "dqn", "--grid", HUGE_GRID], "a sweep runs at most 1,000 trials"),
        (["sweep", "dqn", "--grid", "mode=RS-N,NS-D"], "give --mode instead"),
        (["sweep", "--grid", "tau=0.1", "--grid", "dqn.tau=0.2"], "'dqn.tau' given twice"),
        (["sweep", "--grid", "tau=0.1,0.2,0.1"], "grid key 'tau' lists '0.1' twice"),
        (["record", "dqn", "--seeds", "0-100000"], "at most 100 seeds in one command"),
    ],
)
def test_sizes_past_their_bound_are_one_line_before_anything_is_written(
    tmp_path, args, message, cli
):
    """Every size has a bound: memory a machine cannot hold, or a documented maximum."""
    p = cli(*args, "--root", tmp_path / "rec")
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert not (tmp_path / "rec").exists() or not any((tmp_path / "rec").iterdir())


def test_an_api_sweep_grid_without_values_is_refused():
    import racelog

    for grid, message in (({}, "a sweep needs a grid"), ({"learning_rate": []}, "has no values")):
        with pytest.raises(RacelogError, match=message):
            racelog.sweep(grid=grid, root="/nonexistent-root")


@pytest.mark.slow
def test_a_run_records_its_effective_config_and_where_each_value_came_from(tmp_path, cli):
    (tmp_path / "c.toml").write_text(
        "[dqn]\nbatch_size = 64\ntau = 0.01\n\n[eval]\nmax_steps = 80\n"
    )
    p = cli(
        "record",
        "dqn",
        "--map",
        "barto-small",
        "--mode",
        "RS-N",
        "--episodes",
        "120",
        "--eval-episodes",
        "20",
        "--settings",
        "NS-ZV-D",
        "--config",
        tmp_path / "c.toml",
        "--set",
        "tau=0.02",
        "--set",
        "learning_starts=200",
        "--name",
        "c",
        "--root",
        tmp_path,
    )
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "c" / "run.json").read_text())
    dqn = m["config"]["dqn"]
    assert (dqn["batch_size"], dqn["tau"], dqn["learning_starts"], dqn["episodes"]) == (
        64,
        0.02,
        200,
        120,
    )
    assert m["config"]["eval"]["max_steps"] == 80
    src = m["config_sources"]
    assert src["dqn.batch_size"] == "file" and src["dqn.tau"] == "flag"
    assert src["dqn.episodes"] == "flag" and src["dqn.gamma"] == "default"
    assert src["eval.max_steps"] == "file"


def test_a_study_takes_only_keys_that_name_their_section(tmp_path, cli):
    p = cli("study", "--scale", "smoke", "--set", "tau=0.1", "--root", tmp_path)
    assert p.returncode == 2 and "name their section" in p.stderr and "tau" in p.stderr
    p = cli("study", "--scale", "smoke", "--set", "bc.nope=1", "--root", tmp_path)
    assert p.returncode == 2 and "unknown config key 'bc.nope'" in p.stderr
    assert not (tmp_path / "studies").exists()
