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
) -> dict:
    """A claim that `agent` has the highest (or lowest) rate of `rivals` in every setting."""
    settings = d.settings()
    ok, close, evidence = 0, 0, []
    for s in settings:
        mine = d.value("success", agent, s, rate)
        vals = {a: d.value("success", a, s, rate) for a in rivals}
        best = (max if higher else min)(vals, key=vals.get)
        if higher:
            wins = mine > vals[best] if strict else mine >= vals[best]
        else:
            wins = mine < vals[best] if strict else mine <= vals[best]
        near = not wins and _overlap(d, agent, best, s, rate)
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
                    "evidence": f"{who} {g:.4f}, DAgger {h:.4f}: ratio {ratio:.2f}",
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
    return out
