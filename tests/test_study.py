"""`racelog study` and `racelog report` end to end at smoke scale, on the real pipeline."""

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from conftest import episode_table, exact_means, goal_rates

import racelog
import racelog.views.report
from racelog.agents.evaluation import VALIDATION_SEED_OFFSET
from racelog.experiment.study import METHODS, SCALES
from racelog.learners import datasets
from racelog.model.settings import EVAL_SETTINGS
from racelog.store.queries import run_query
from racelog.store.studies import Study
from racelog.views.report import LEARNERS

SMOKE = SCALES["smoke"]


SID = "g-s0"  # seed 0 of the shared smoke studies (conftest.smoke_seeds)


@pytest.fixture(scope="module")
def smoke(smoke_seeds):
    """One smoke-scale study on barto-small and its report."""
    root = smoke_seeds
    study = Study.load(root, SID)
    assert set(study.manifest["picks"]) == set(METHODS)
    return root, study, root / "report-s0"


def test_every_job_recorded_a_finished_run(smoke):
    root, study, _ = smoke
    m = study.manifest
    assert m["status"] == "finished" and m["config"]["scale"] == "smoke"
    jobs = m["jobs"]
    # 6 data sets, 4 DQN modes, 2 NS modes with exploring starts, 4 imitation learners x 6
    # data sets, validation, the two evaluations (overall and per-setting picks)
    assert len(jobs) == 6 + 4 + 2 + 24 + 3
    assert all(j["status"] == "finished" for j in jobs.values())
    for j in jobs.values():
        if j["run_id"]:
            run = json.loads((root / j["run_id"] / "run.json").read_text())
            assert run["status"] == "finished" and run["seed"] in (0, VALIDATION_SEED_OFFSET)
        else:
            assert Path(j["output"]).is_file()
    dqn = json.loads((root / f"{SID}-dqn-RS-N" / "run.json").read_text())
    assert dqn["counts"]["episodes"] == SMOKE.dqn_episodes
    for mode in ("NS-D", "NS-N"):
        paper = json.loads((root / f"{SID}-dqn-{mode}" / "run.json").read_text())["config"]["dqn"]
        x = json.loads((root / f"{SID}-dqnx-{mode}" / "run.json").read_text())["config"]["dqn"]
        assert paper["explore_starts"] == 0 and x["explore_starts"] == 0.5
        assert {k: v for k, v in x.items() if k != "explore_starts"} == {
            k: v for k, v in paper.items() if k != "explore_starts"
        }


def test_final_evaluation_covers_every_method_and_setting(smoke):
    root, study, _ = smoke
    ep = episode_table(root, study.manifest["eval_run"])
    agents = set(np.unique(ep["agent"]))
    assert agents == {*METHODS, "expert", "optimal"}
    for a in agents:
        for s in EVAL_SETTINGS:
            mine = ep["episode"][(ep["agent"] == a) & (ep["setting"] == s)]
            assert sorted(mine) == list(range(SMOKE.eval_episodes))
    # shared initial states: episode i of a setting starts alike for every agent
    key = ["start_x", "start_y", "start_vx", "start_vy"]
    for s in EVAL_SETTINGS:
        starts = {
            a: np.stack([ep[k][(ep["agent"] == a) & (ep["setting"] == s)] for k in key])
            for a in agents
        }
        ref = starts["optimal"]
        assert all(np.array_equal(v, ref) for v in starts.values())


def test_picks_are_the_best_candidates_on_validation(smoke):
    root, study, _ = smoke
    rates = goal_rates(root, study.manifest["validation_run"])
    mean = {}
    for (a, _s), r in rates.items():
        mean.setdefault(a, []).append(r)
    mean = {a: float(np.mean(v)) for a, v in mean.items()}
    # DQN best+final per mode and per NS mode with exploring starts, each imitation run's best
    assert len(mean) == 4 * 2 + 2 * 2 + 4 * 6
    for method, pick in study.manifest["picks"].items():
        mine = {a: v for a, v in mean.items() if a.split(".")[0] == method}
        assert pick["validation_goal_rate"] == pytest.approx(max(mine.values()))
        assert mine[pick["candidate"]] == pytest.approx(max(mine.values()))
        run_id, _, name = pick["agent"].partition(":")
        assert (root / run_id / "agents" / f"{name}.json").is_file()


def test_a_runs_own_snapshot_scores_are_the_validation_runs(smoke):
    """The per-setting pick scores MLP and DAgger snapshots by their run's own selection:
    on the same seed, starts and episodes as the study's validation run."""
    root, study, _ = smoke
    rates = goal_rates(root, study.manifest["validation_run"])
    checked = 0
    for name, job in study.manifest["jobs"].items():
        if not name.startswith(("mlp-", "dagger-")):
            continue
        sel = json.loads((root / job["run_id"] / "run.json").read_text())["selection"]
        mine = sel["validation_goal_rates"][sel["chosen"]]
        assert set(mine) == set(EVAL_SETTINGS)
        for s, rate in mine.items():
            assert rate == pytest.approx(rates[name.replace("-", ".", 1), s])
            checked += 1
    assert checked == 12 * len(EVAL_SETTINGS)


def test_per_setting_picks_are_the_best_candidate_of_each_setting(smoke):
    root, study, _ = smoke
    m = study.manifest
    scores = m["candidate_scores"]
    # every MLP epoch and DAgger iteration of the 6 data sets, beside the validation run's
    per_method = {meth: {r["candidate"] for r in scores if r["method"] == meth} for meth in METHODS}
    assert len(per_method["mlp"] - {f"mlp.{r}" for r in datasets.RECIPES}) == 6 * SMOKE.epochs
    assert len(per_method["dagger"] - {f"dagger.{r}" for r in datasets.RECIPES}) == (
        6 * SMOKE.dagger_iterations
    )
    assert len(per_method["lr"]) == 6 and len(per_method["dqn"]) == 8
    for meth, by_setting in m["picks_per_setting"].items():
        assert set(by_setting) == set(EVAL_SETTINGS)
        for s, pick in by_setting.items():
            mine = [r["goal_rate"] for r in scores if r["method"] == meth and r["setting"] == s]
            assert pick["validation_goal_rate"] == max(mine) and pick["candidates"] == len(mine)
            run_id, _, name = pick["agent"].partition(":")
            assert (root / run_id / "agents" / f"{name}.json").is_file()
    paper = goal_rates(root, m["eval_paper_run"])
    view = racelog.views.report.build(root, SID).per_setting
    for meth in METHODS:
        for s in EVAL_SETTINGS:
            assert view.value("success", meth, s, "goal_rate") == pytest.approx(
                paper[f"{meth}.{s}", s]
            )
    assert view.value("success", "expert", "NS-ZV-D", "goal_rate") == 1.0


def test_report_numbers_are_the_queries_numbers(smoke):
    root, study, out = smoke
    report = json.loads((out / "report.json").read_text())
    cols, rows = run_query("success_rate", root, [study.manifest["eval_run"]])
    from_sql = {(r[cols.index("agent")], r[cols.index("setting")]): r for r in rows}
    independent = goal_rates(root, study.manifest["eval_run"])
    assert len(report["success"]) == len(from_sql) == 8 * 6
    md = (out / "report.md").read_text()
    for row in report["success"]:
        key = (row["agent"], row["setting"])
        assert row["goal_rate"] == from_sql[key][cols.index("goal_rate")]
        assert row["goal_rate"] == pytest.approx(independent[key], abs=5e-5)
        assert row["crash_rate"] == from_sql[key][cols.index("crash_rate")]
    # the markdown table carries the same rows
    for row in report["success"]:
        line = f"| {row['setting']} | {row['agent']} | {row['n']} |"
        assert line in md
    # the ceiling: optimal's exact goal probability is at least what any agent reached,
    # up to sampling noise, and 1 where the deterministic start is solvable
    for c in report["ceiling"]:
        assert 0 <= c["optimal_goal_probability"] <= 1
        if c["agent"] == "expert" and c["setting"].endswith("-D"):
            assert c["goal_rate"] == pytest.approx(c["optimal_goal_probability"], abs=1e-4)


def test_findings_follow_from_the_numbers(smoke):
    root, study, out = smoke
    report = json.loads((out / "report.json").read_text())
    run = study.manifest["eval_run"]
    overall = [f for f in report["findings"] if f["selection"] == "overall"]
    assert len(overall) == 13
    per_setting = [f for f in report["findings"] if f["selection"] == "per setting"]
    assert {f["claim"] for f in per_setting} == {f["claim"] for f in overall}
    # every agent of the study is deterministic: each claim is judged on exact figures
    assert {f["basis"] for f in report["findings"]} == {"exact"}
    exact = {f["claim"]: f["verdict"] for f in overall}
    p_goal, p_crash = exact_means(root, run, "p_goal"), exact_means(root, run, "p_crash")
    learned = [a for a in LEARNERS]
    perfect = sum(p_goal[a, "NS-ZV-D"] == 1.0 for a in learned)
    verdict = exact["every learned agent reaches the goal in 100% of NS-ZV-D episodes"]
    want = {len(learned): "confirmed", 0: "not confirmed"}.get(perfect, "partly")
    assert verdict.startswith(want)
    above = sum(
        100 * p_goal["expert", s] - 50 * p_crash["expert", s]
        > 100 * p_goal["dqn", s] - 50 * p_crash["dqn", s]
        for s in EVAL_SETTINGS
    )
    verdict = exact["the A* expert's cumulative reward is above DQN's"]
    assert verdict.startswith({6: "confirmed", 0: "not confirmed"}.get(above, "partly confirmed"))
    # the verdicts on the sampled rates alone, judged here from the episodes themselves
    rates = goal_rates(root, run)
    by_claim = {f["claim"]: f["sampled_verdict"] for f in overall}
    perfect = sum(rates[a, "NS-ZV-D"] == 1.0 for a in learned)
    verdict = by_claim["every learned agent reaches the goal in 100% of NS-ZV-D episodes"]
    want = {len(learned): "confirmed", 0: "not confirmed"}.get(perfect, "partly confirmed")
    assert verdict.startswith(want)
    shown = [s for s in EVAL_SETTINGS if s != "NS-ZV-D"]
    worst = sum(
        max(rates["lr", s], rates["lda", s]) < min(rates[a, s] for a in ("dqn", "dagger", "mlp"))
        for s in shown
    )
    verdict = by_claim[
        "the linear agents (LR, LDA) reach the goal least often (settings but NS-ZV-D)"
    ]
    want = {len(shown): "confirmed", 0: "not confirmed"}.get(worst, "partly confirmed")
    assert verdict.startswith(want)
    ep = episode_table(root, study.manifest["eval_run"])

    def reward(a, s):
        return float(ep["total_reward"][(ep["agent"] == a) & (ep["setting"] == s)].mean())

    above = sum(reward("expert", s) > reward("dqn", s) for s in EVAL_SETTINGS)
    verdict = by_claim["the A* expert's cumulative reward is above DQN's"]
    want = {6: "confirmed", 0: "not confirmed"}.get(above, "partly confirmed")
    assert verdict.startswith(want)
    others = [a for a in LEARNERS if a != "dqn"]
    wins = sum(all(rates["dqn", s] >= rates[a, s] for a in others) for s in EVAL_SETTINGS)
    verdict = by_claim["DQN reaches the goal most often of the learned agents in every setting"]
    expected = {6: "confirmed", 0: "not confirmed"}.get(wins, f"partly confirmed ({wins} of 6")
    assert verdict.startswith(expected)
    g, h = rates["dqn", "NS-ZV-N"], rates["dagger", "NS-ZV-N"]
    ratio_claim = "DQN reaches the goal more than 1.5 times as often as DAgger in NS-ZV-N"
    wanted = "confirmed" if g > 0 and (h == 0 or g / h > 1.5) else "not confirmed"
    assert by_claim[ratio_claim] == wanted
    g = rates["dqnx", "NS-ZV-N"]
    ratio_claim = ratio_claim.replace("DQN", "DQN trained from the start line")
    wanted = "confirmed" if g > 0 and (h == 0 or g / h > 1.5) else "not confirmed"
    assert by_claim[ratio_claim] == wanted


def test_figures_are_real_images(smoke):
    _, _, out = smoke
    names = [
        "fig1_success.png",
        "fig2_return_steps.png",
        "fig3_action_quality.png",
        "fig4_traces.png",
        "fig5_training.png",
        "fig6_start_cells.png",
        "fig8_exact_cells.png",  # the evaluation records exact figures by default
    ]
    md = (out / "report.md").read_text()
    for name in names:
        img = mpimg.imread(out / name)
        assert img.shape[0] > 300 and img.shape[1] > 300, name
        rgb = img[..., :3].reshape(-1, 3)
        assert rgb.std() > 0.05, name
        assert len(np.unique((rgb * 255).astype(np.uint8), axis=0)) > 20, name
        assert f"]({name})" in md


def test_a_claim_is_judged_on_exact_figures_only_where_every_agent_compared_has_them():
    from racelog.views.report.data import ReportData
    from racelog.views.report.findings import findings

    def rows(agent, setting, goal, crash):  # sampled rates with wide 95% intervals
        return {"agent": agent, "setting": setting, "goal_rate": goal, "crash_rate": crash,
                "goal_lo": goal - 0.1, "goal_hi": goal + 0.1,
                "crash_lo": crash - 0.1, "crash_hi": crash + 0.1}  # fmt: skip

    agents = ["dqn", "dagger", "mlp"]
    # sampled: DAgger ahead of DQN in NS-ZV-D; exact: DQN ahead in both settings
    success = [rows("dqn", s, 0.50, 0.5) for s in ("NS-ZV-D", "RS-ZV-D")]
    success += [rows(a, s, 0.55, 0.45) for a in agents[1:] for s in ("NS-ZV-D", "RS-ZV-D")]
    exact = [{"agent": a, "setting": s, "p_goal": 0.9 if a == "dqn" else 0.8}
             for a in agents for s in ("NS-ZV-D", "RS-ZV-D")]  # fmt: skip
    d = ReportData(study={}, success=success, exact=exact)
    claim = "DQN reaches the goal most often of the learned agents in every setting"

    def judged(data):
        return next(f for f in findings(data) if f["claim"] == claim)

    f = judged(d)
    assert (f["verdict"], f["basis"]) == ("confirmed", "exact")
    f = judged(d.sampled_view())
    assert f["basis"] == "sampled"
    assert f["verdict"] == "not confirmed; the rest within the 95% intervals"
    # MLP has no exact figure in RS-ZV-D: that setting falls back to sampled rates
    d.exact = [r for r in exact if (r["agent"], r["setting"]) != ("mlp", "RS-ZV-D")]
    f = judged(d)
    assert f["basis"] == "exact in 1 of 2 settings, sampled in the rest"
    assert f["verdict"].startswith("partly confirmed (1 of 2")


def test_the_seeds_table_names_only_verdicts_that_differ_beyond_the_interval_note():
    from racelog.views.report.seeds import SeedsData, _changed

    d = SeedsData(studies=["a", "b"], seeds=[0, 1], per_seed=[])
    claim = {"claim": "c", "selection": "overall"}
    d.findings = [claim | {"verdicts": ["partly confirmed (3 of 6)", "confirmed"],
                           "sampled_verdicts": ["partly confirmed (3 of 6; 2 more within the "
                                                "95% intervals)", "confirmed"]}]  # fmt: skip
    assert _changed(d).startswith("No verdict differs")
    d.findings[0]["verdicts"][1] = "partly confirmed (5 of 6)"
    assert _changed(d).endswith("c (overall: seed 1).")
