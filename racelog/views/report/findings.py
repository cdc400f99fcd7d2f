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


def _basis(exact: list[bool]) -> str:
    """What a verdict was judged on: exact figures, sampled rates, or both by setting."""
    if exact and all(exact):
        return "exact"
    if not any(exact):
        return "sampled"
    return f"exact in {sum(exact)} of {len(exact)} settings, sampled in the rest"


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
    ok, close, evidence, exact = 0, 0, [], []
    for s in settings:
        got, is_exact = d.figures(table, rate, [agent, *rivals], s)
        mine = got.pop(agent)
        best = (max if higher else min)(got, key=got.get)
        if higher:
            wins = mine > got[best] if strict else mine >= got[best]
        else:
            wins = mine < got[best] if strict else mine <= got[best]
        sampled_rate = table == "success" and not is_exact
        near = sampled_rate and not wins and _overlap(d, agent, best, s, rate)
        ok, close = ok + wins, close + near
        exact.append(is_exact)
        evidence.append(
            f"{s}: {agent} {mine:.4f} vs {best} {got[best]:.4f}"
            + (" (within the 95% intervals)" if near else "")
        )
    return {
        "claim": claim,
        "evidence": "; ".join(evidence),
        "verdict": _verdict(ok, len(settings), close),
        "basis": _basis(exact),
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
            got, is_exact = d.figures("success", "goal_rate", [dqn, "dagger"], "NS-ZV-N")
            g, h = got[dqn], got["dagger"]
            ratio = g / h if h > 0 else math.inf
            out.append(
                {
                    "claim": f"{who} reaches the goal more than 1.5 times as often as DAgger "
                    "in NS-ZV-N",
                    "evidence": f"{who} {g:.4f}, DAgger {h:.4f}: "
                    + (f"ratio {ratio:.2f}" if h > 0 else "no ratio (DAgger never reached it)"),
                    "verdict": _verdict(int(g > 0 and ratio > 1.5), 1),
                    "basis": _basis([is_exact]),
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
        got = {s: d.figures("action_quality", "optimal", ["mlp", *rivals], s) for s in q_settings}
        opt = {(a, s): got[s][0][a] for a in ["mlp", *rivals] for s in q_settings}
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
                "basis": _basis([got[s][1] for s in q_settings]),
            }
        )
    if {"dqn", "expert"} <= agents:
        got = {s: d.figures("steps_to_goal", "mean_steps", ["dqn", "expert"], s) for s in settings}
        pairs = [(s, v["dqn"], v["expert"], e) for s, (v, e) in got.items()]
        pairs = [p for p in pairs if not (math.isnan(p[1]) or math.isnan(p[2]))]
        more = [p for p in pairs if p[1] > p[2]]
        out.append(
            {
                "claim": "DQN takes more steps to the goal than the optimal expert",
                "evidence": "; ".join(f"{s}: DQN {a:.2f} vs expert {b:.2f}" for s, a, b, _ in pairs)
                or "DQN reached the goal in no setting",
                "verdict": _verdict(len(more), len(pairs)),
                "basis": _basis([p[3] for p in pairs]),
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
        rates, is_exact = d.figures("success", "goal_rate", learned, "NS-ZV-D")
        out.append(
            {
                "claim": "every learned agent reaches the goal in 100% of NS-ZV-D episodes",
                "evidence": ", ".join(f"{a} {r:.4f}" for a, r in rates.items()),
                "verdict": _verdict(sum(r == 1.0 for r in rates.values()), len(rates)),
                "basis": _basis([is_exact]),
            }
        )
    linear = [a for a in ("lr", "lda") if a in agents]
    nonlinear = [a for a in ("dqn", "dagger", "mlp") if a in agents]
    shown = [s for s in settings if s != "NS-ZV-D"]  # the paper plots these
    if linear and nonlinear and shown:
        ok, evidence, exact = 0, [], []
        for s in shown:
            got, is_exact = d.figures("success", "goal_rate", linear + nonlinear, s)
            top = max(got[a] for a in linear)
            low = min(nonlinear, key=got.get)
            ok += top < got[low]
            exact.append(is_exact)
            evidence.append(f"{s}: best linear {top:.4f} vs {low} {got[low]:.4f}")
        out.append(
            {
                "claim": "the linear agents (LR, LDA) reach the goal least often (settings "
                "but NS-ZV-D)",
                "evidence": "; ".join(evidence),
                "verdict": _verdict(ok, len(shown)),
                "basis": _basis(exact),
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
        got = {s: d.figures("returns", "mean_total_reward", ["expert", "dqn"], s) for s in settings}
        rows = [(s, v["expert"], v["dqn"]) for s, (v, _) in got.items()]
        out.append(
            {
                "claim": "the A* expert's cumulative reward is above DQN's",
                "evidence": "; ".join(f"{s}: expert {e:.2f} vs DQN {q:.2f}" for s, e, q in rows),
                "verdict": _verdict(sum(e > q for _, e, q in rows), len(rows)),
                "basis": _basis([e for _, e in got.values()]),
            }
        )
    if "dqn" in agents and linear:
        ok, total, evidence, exact = 0, 0, [], []
        for s in settings:
            got, is_exact = d.figures("steps_to_goal", "mean_steps", ["dqn", *linear], s)
            mine = got.pop("dqn")
            theirs = {a: v for a, v in got.items() if not math.isnan(v)}
            if math.isnan(mine) or not theirs:
                continue
            total += 1
            exact.append(is_exact)
            ok += all(mine > v for v in theirs.values())
            evidence.append(
                f"{s}: DQN {mine:.2f} vs " + ", ".join(f"{a} {v:.2f}" for a, v in theirs.items())
            )
        out.append(
            {
                "claim": "DQN takes more steps to the goal than even the linear classifiers",
                "evidence": "; ".join(evidence) or "no setting where both reach the goal",
                "verdict": _verdict(ok, total),
                "basis": _basis(exact),
            }
        )
    q_settings = [s for s in QUALITY_SETTINGS if s in settings]
    active = [a for a in ("dagger", "dqn") if a in agents]
    if "mlp" in agents and active and q_settings:
        ok, evidence, exact = 0, [], []
        for s in q_settings:
            secure, e1 = d.figures("action_quality", "secure", ["mlp", *active], s)
            fatal, e2 = d.figures("action_quality", "fatal", ["mlp", *active], s)
            exact.append(e1 and e2)
            parts = [f"MLP secure {secure['mlp']:.4f} fatal {fatal['mlp']:.4f}"]
            for a in active:
                ok += secure[a] > secure["mlp"] and fatal[a] > fatal["mlp"]
                parts.append(f"{a} secure {secure[a]:.4f} fatal {fatal[a]:.4f}")
            evidence.append(f"{s}: " + ", ".join(parts))
        out.append(
            {
                "claim": "DAgger and DQN choose both secure and fatal actions more often than "
                "passive MLP imitation",
                "evidence": "; ".join(evidence),
                "verdict": _verdict(ok, len(q_settings) * len(active)),
                "basis": _basis(exact),
            }
        )
    return out
