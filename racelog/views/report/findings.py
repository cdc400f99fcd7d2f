"""The paper's findings tested against a study's numbers: confirmed / partly confirmed /
not confirmed, with the evidence."""

from __future__ import annotations

import math

from racelog.views.report.data import LEARNERS, PASSIVE, QUALITY_SETTINGS, ReportData


def _verdict(ok: int, total: int, close: int = 0) -> str:
    """confirmed / partly confirmed (ok of total) / not confirmed; ``close`` counts the
    settings that go against the claim by less than the 95% intervals can tell apart."""
    if total == 0:
        return "not testable (agents missing)"
    if ok == total:
        return "confirmed"
    if not close:
        note = ""
    elif close == total - ok:
        note = "; the rest within the 95% intervals"
    else:
        note = f"; {close} more within the 95% intervals"
    return f"partly confirmed ({ok} of {total}{note})" if ok else f"not confirmed{note}"


def _overlap(d: ReportData, a: str, b: str, s: str, rate: str) -> bool:
    """Do the 95% Wilson intervals of two agents' rates in one setting overlap?"""
    lo, hi = rate.replace("_rate", "_lo"), rate.replace("_rate", "_hi")
    a_lo, a_hi = d.value("success", a, s, lo), d.value("success", a, s, hi)
    b_lo, b_hi = d.value("success", b, s, lo), d.value("success", b, s, hi)
    return a_lo <= b_hi and b_lo <= a_hi


def _leads(
    d: ReportData,
    agent: str,
    rivals: list[str],
    rate: str,
    claim: str,
    higher: bool = True,
    strict: bool = False,
    table: str = "success",
) -> dict:
    """A claim that `agent` has the highest (or lowest) value of `rivals` in every setting
    (a rate of the success table, with its intervals, or a column of another table)."""
    settings = d.settings()
    ok, close, evidence = 0, 0, []
    for s in settings:
        mine = d.value(table, agent, s, rate)
        vals = {a: d.value(table, a, s, rate) for a in rivals}
        best = (max if higher else min)(vals, key=vals.get)
        if higher:
            wins = mine > vals[best] if strict else mine >= vals[best]
        else:
            wins = mine < vals[best] if strict else mine <= vals[best]
        near = table == "success" and not wins and _overlap(d, agent, best, s, rate)
        ok, close = ok + wins, close + near
        evidence.append(
            f"{s}: {agent} {mine:.4f} vs {best} {vals[best]:.4f}"
            + (" (within the 95% intervals)" if near else "")
        )
    return {
        "claim": claim,
        "evidence": "; ".join(evidence),
        "verdict": _verdict(ok, len(settings), close),
    }


def findings(d: ReportData) -> list[dict]:
    """The paper's findings (section 5), tested on this study's numbers."""
    out = []
    agents, settings = set(d.agents()), d.settings()
    others = [a for a in LEARNERS if a in agents and a != "dqn"]
    if "dqn" in agents and others:
        out.append(
            _leads(
                d,
                "dqn",
                others,
                "goal_rate",
                "DQN reaches the goal most often of the learned agents in every setting",
            )
        )
    for dqn, who in (("dqn", "DQN"), ("dqnx", "DQN trained from the start line")):
        if {dqn, "dagger"} <= agents and "NS-ZV-N" in settings:
            g = d.value("success", dqn, "NS-ZV-N", "goal_rate")
            h = d.value("success", "dagger", "NS-ZV-N", "goal_rate")
            ratio = g / h if h > 0 else math.inf
            out.append(
                {
                    "claim": f"{who} reaches the goal more than 1.5 times as often as DAgger "
                    "in NS-ZV-N",
                    "evidence": f"{who} {g:.4f}, DAgger {h:.4f}: "
                    + (f"ratio {ratio:.2f}" if h > 0 else "no ratio (DAgger never reached it)"),
                    "verdict": _verdict(int(g > 0 and ratio > 1.5), 1),
                }
            )
    passive = [a for a in PASSIVE if a in agents]
    if "dagger" in agents and passive:
        out.append(
            _leads(
                d,
                "dagger",
                passive,
                "goal_rate",
                "DAgger reaches the goal more often than passive imitation (LR, LDA, MLP)",
                strict=True,
            )
        )
    q_settings = [s for s in QUALITY_SETTINGS if s in settings]
    rivals = [a for a in ("dagger", "dqn") if a in agents]
    if "mlp" in agents and rivals and q_settings:
        opt = {
            (a, s): d.value("action_quality", a, s, "optimal")
            for a in ["mlp", *rivals]
            for s in q_settings
        }
        wins = [s for s in q_settings if all(opt["mlp", s] > opt[a, s] for a in rivals)]
        out.append(
            {
                "claim": "passive MLP imitation picks optimal actions more often than DAgger "
                "and DQN",
                "evidence": "; ".join(
                    f"{s}: MLP {opt['mlp', s]:.4f} vs "
                    + ", ".join(f"{a} {opt[a, s]:.4f}" for a in rivals)
                    for s in q_settings
                ),
                "verdict": _verdict(len(wins), len(q_settings)),
            }
        )
    if {"dqn", "expert"} <= agents:
        pairs = [
            (
                s,
                d.value("steps_to_goal", "dqn", s, "mean_steps"),
                d.value("steps_to_goal", "expert", s, "mean_steps"),
            )
            for s in settings
        ]
        pairs = [p for p in pairs if not (math.isnan(p[1]) or math.isnan(p[2]))]
        more = [p for p in pairs if p[1] > p[2]]
        out.append(
            {
                "claim": "DQN takes more steps to the goal than the optimal expert",
                "evidence": "; ".join(f"{s}: DQN {a:.2f} vs expert {b:.2f}" for s, a, b in pairs)
                or "DQN reached the goal in no setting",
                "verdict": _verdict(len(more), len(pairs)),
            }
        )
    if "dqn" in agents and others:
        out.append(
            _leads(
                d,
                "dqn",
                others,
                "crash_rate",
                "DQN crashes least often of the learned agents (RL drives more safely)",
                higher=False,
            )
        )
    out += _more_findings(d, agents, settings, others)
    return out


def _more_findings(d: ReportData, agents: set, settings: list[str], others: list[str]) -> list:
    """The rest of the paper's Results and Discussion."""
    out = []
    learned = [a for a in LEARNERS if a in agents]
    if learned and "NS-ZV-D" in settings:
        rates = {a: d.value("success", a, "NS-ZV-D", "goal_rate") for a in learned}
        out.append(
            {
                "claim": "every learned agent reaches the goal in 100% of NS-ZV-D episodes",
                "evidence": ", ".join(f"{a} {r:.4f}" for a, r in rates.items()),
                "verdict": _verdict(sum(r == 1.0 for r in rates.values()), len(rates)),
            }
        )
    linear = [a for a in ("lr", "lda") if a in agents]
    nonlinear = [a for a in ("dqn", "dagger", "mlp") if a in agents]
    shown = [s for s in settings if s != "NS-ZV-D"]  # the paper plots these
    if linear and nonlinear and shown:
        ok, evidence = 0, []
        for s in shown:
            top = max(d.value("success", a, s, "goal_rate") for a in linear)
            low = min(nonlinear, key=lambda a, s=s: d.value("success", a, s, "goal_rate"))
            low_rate = d.value("success", low, s, "goal_rate")
            ok += top < low_rate
            evidence.append(f"{s}: best linear {top:.4f} vs {low} {low_rate:.4f}")
        out.append(
            {
                "claim": "the linear agents (LR, LDA) reach the goal least often (settings "
                "but NS-ZV-D)",
                "evidence": "; ".join(evidence),
                "verdict": _verdict(ok, len(shown)),
            }
        )
    if "dqn" in agents and others:
        out.append(
            _leads(
                d,
                "dqn",
                others,
                "mean_total_reward",
                "DQN has the highest cumulative reward of the learned agents",
                table="returns",
            )
        )
    if {"dqn", "expert"} <= agents:
        rows = [
            (
                s,
                d.value("returns", "expert", s, "mean_total_reward"),
                d.value("returns", "dqn", s, "mean_total_reward"),
            )
            for s in settings
        ]
        out.append(
            {
                "claim": "the A* expert's cumulative reward is above DQN's",
                "evidence": "; ".join(f"{s}: expert {e:.2f} vs DQN {q:.2f}" for s, e, q in rows),
                "verdict": _verdict(sum(e > q for _, e, q in rows), len(rows)),
            }
        )
    if "dqn" in agents and linear:
        ok, total, evidence = 0, 0, []
        for s in settings:
            mine = d.value("steps_to_goal", "dqn", s, "mean_steps")
            theirs = {a: d.value("steps_to_goal", a, s, "mean_steps") for a in linear}
            theirs = {a: v for a, v in theirs.items() if not math.isnan(v)}
            if math.isnan(mine) or not theirs:
                continue
            total += 1
            ok += all(mine > v for v in theirs.values())
            evidence.append(
                f"{s}: DQN {mine:.2f} vs " + ", ".join(f"{a} {v:.2f}" for a, v in theirs.items())
            )
        out.append(
            {
                "claim": "DQN takes more steps to the goal than even the linear classifiers",
                "evidence": "; ".join(evidence) or "no setting where both reach the goal",
                "verdict": _verdict(ok, total),
            }
        )
    q_settings = [s for s in QUALITY_SETTINGS if s in settings]
    active = [a for a in ("dagger", "dqn") if a in agents]
    if "mlp" in agents and active and q_settings:
        ok, evidence = 0, []
        for s in q_settings:
            ref = {k: d.value("action_quality", "mlp", s, k) for k in ("secure", "fatal")}
            parts = [f"MLP secure {ref['secure']:.4f} fatal {ref['fatal']:.4f}"]
            for a in active:
                v = {k: d.value("action_quality", a, s, k) for k in ("secure", "fatal")}
                ok += v["secure"] > ref["secure"] and v["fatal"] > ref["fatal"]
                parts.append(f"{a} secure {v['secure']:.4f} fatal {v['fatal']:.4f}")
            evidence.append(f"{s}: " + ", ".join(parts))
        out.append(
            {
                "claim": "DAgger and DQN choose both secure and fatal actions more often than "
                "passive MLP imitation",
                "evidence": "; ".join(evidence),
                "verdict": _verdict(ok, len(q_settings) * len(active)),
            }
        )
    return out
