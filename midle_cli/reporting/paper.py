"""The paper's claims against the project's verdicts: one row per claim and setting, from the reports of a study.

Each row names the claim (H1-H7), the figure or section of the paper it comes from, the setting
(task, learner and where the learning rule comes from), the verdict the report gave with the
numbers behind it, what the paper reports, and whether the two agree. Every number is read from
a report's stats.json; none is recomputed here.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from midle_cli.learners import paper_expects_h3_to_fail
from midle_cli.reporting.document import fmt

SUPPORTED, NOT_SUPPORTED = "supported", "not supported"


class Part(NamedTuple):
    """One report of the study and how to label it."""

    chain: str
    """The chain (or pooled chain) that made the report."""
    setting: str
    """Task and learner with where the rule comes from, e.g. 'robot-arm, likelihood (the paper's gradient rule)'."""
    report: str
    """The report artifact's id."""
    stats: dict[str, Any]
    """Its stats.json."""


PAPER = {  # claim: (where in the paper, what the paper reports)
    "H1": ("Figure 2", "supported: over 50 epochs the log-likelihood of the human's actions rises while the theta error falls, "
                       "for the gradient and the threshold learner on the arm and the lander"),
    "H2": ("Figure 3", "supported: Active Teach about as good as Oracle, aligning theta significantly faster than Passive Learn "
                       "and Random, in every setting"),
    "H3": ("Figure 3", "supported in every setting but one: on the arm the threshold learner keeps the robot teaching"),
    "H4": ("Figure 4", "supported: Learning Assist aligns theta faster than Static Assist on goal and preference influence"),
    "H5": ("Figure 4", "supported: Learning Assist reaches a lower task cost than Static Assist"),
    "H6": ("user study", "supported: strategy main effect F(1, 19) = 12.943, p = 0.001 (ANOVA, dynamics as random effect); "
                         "strategy x stage p = 0.098"),
    "H7": ("user study", "not supported: no significant effect of the strategy on the survey (p = 0.689, p = 0.299)"),
}


def expected(hid: str, stats: dict[str, Any]) -> str:
    """The verdict the paper reports for this claim in this report's setting."""
    ev = stats.get("evaluation") or {}
    if hid == "H3" and paper_expects_h3_to_fail(ev.get("task"), ev.get("learner")):
        return NOT_SUPPORTED
    return NOT_SUPPORTED if hid == "H7" else SUPPORTED


def _metric(stats: dict[str, Any], baseline: str, name: str) -> float | None:
    for entry in stats["evaluation"]["summary"]:
        if entry["baseline"] == baseline:
            value: float | None = entry["metrics"][name]["mean"]
            return value
    return None


def _numbers(hid: str, stats: dict[str, Any], h: dict[str, Any]) -> str:
    """The numbers behind one verdict, in words."""
    p = f"p = {fmt(h['p_value'], 3)}" if h.get("p_value") is not None else "no p"
    if hid == "H1":
        f = stats["fit"]
        return (f"val log-lik/step {fmt(f['val_loglik_epoch0'], 3)} → {fmt(f['val_loglik_best'], 3)}, theta error "
                f"{fmt(f['theta_error_epoch0'], 3)} → {fmt(f['theta_error_best'], 3)} (theta^_0 held: "
                f"{fmt(f['theta_error_reference_best'], 3)}); {p}")
    if hid in ("H2", "H3"):
        auc = ", ".join(f"{b} {fmt(_metric(stats, b, 'theta_error_auc'), 3)}" for b in ("active-teach", "oracle", "passive-learn", "random"))
        if hid == "H2":
            return f"theta-error AUC {auc}; {p}"
        last, first = _metric(stats, "active-teach", "effort_last_quarter"), _metric(stats, "active-teach", "effort_first_quarter")
        ratio = None if last is None or not first else last / first
        return f"Active Teach effort last / first quarter {fmt(ratio, 3)}; {p}"
    if hid in ("H4", "H5"):
        metric, what = ("theta_error_auc", "theta-error AUC") if hid == "H4" else ("task_cost_total", "task cost")
        return (f"{what} learning-assist {fmt(_metric(stats, 'learning-assist', metric), 3)} vs static-assist "
                f"{fmt(_metric(stats, 'static-assist', metric), 3)}; {p}")
    if hid == "H6" and h["tests"]:
        return "; ".join(f"{t['name']}: {fmt(t['statistic'], 4)}, p = {fmt(t['p_value'], 3)}" for t in h["tests"])
    return h["reason"]


def _applies(hid: str, stats: dict[str, Any]) -> bool:
    """Whether the report holds what the claim is about (a fit for H1, a family's evaluation for H2-H5, a study for H6)."""
    ev = stats.get("evaluation") or {}
    return {"H1": stats.get("fit") is not None, "H2": ev.get("family") == "teaching", "H3": ev.get("family") == "teaching",
            "H4": ev.get("family") == "assistance", "H5": ev.get("family") == "assistance",
            "H6": (stats.get("user_study") or {}).get("status") == "analysed", "H7": False}[hid]


def claims(parts: list[Part]) -> list[dict[str, Any]]:
    """One row per claim and report that bears on it, in the order of the paper; H7 (the survey) once, not testable."""
    rows = []
    for hid in PAPER:
        for part in parts:
            if not _applies(hid, part.stats):
                continue
            h = next(x for x in part.stats["hypotheses"] if x["id"] == hid)
            each = h.get("per_evaluation")
            alone = f" (alone: {sum(e['verdict'] == SUPPORTED for e in each)} of {len(each)} seeds)" if each else ""
            want = expected(hid, part.stats)
            agrees = None if h["verdict"] == "not testable" else h["verdict"] == want
            rows.append({"claim": hid, "where": PAPER[hid][0], "setting": part.setting, "chain": part.chain, "report": part.report,
                         "verdict": h["verdict"] + alone, "numbers": _numbers(hid, part.stats, h), "paper": PAPER[hid][1],
                         "paper_verdict": want, "agrees": agrees})
    rows.append({"claim": "H7", "where": PAPER["H7"][0], "setting": "survey", "chain": None, "report": None, "verdict": "not testable",
                 "numbers": "Likert answers are not part of any midle artifact", "paper": PAPER["H7"][1],
                 "paper_verdict": NOT_SUPPORTED, "agrees": None})
    return rows


def table(rows: list[dict[str, Any]]) -> list[str]:
    """The claims as a Markdown table (the first table of the combined report and of docs/reproduction.md's)."""
    agree = {True: "yes", False: "**no**", None: "—"}
    out = ["| claim | in the paper | setting | verdict here | numbers here | the paper | as in the paper |", "| --- " * 7 + "|"]
    for r in rows:
        cells = [r["claim"], r["where"], r["setting"], r["verdict"], r["numbers"], r["paper"], agree[r["agrees"]]]
        out.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return out


def markdown(study: str, rows: list[dict[str, Any]], parts: list[Part], figures: list[tuple[str, str, str]]) -> str:
    """The combined report: the claims table first, then each report with its figures ((part's chain, file, title))."""
    lines = [f"# The paper's claims: study {study}", "", *table(rows), "",
             "Verdicts are those of each chain's `midle report` (criteria fixed in the code); 'as in the paper' compares them "
             "with what the paper reports for the same claim and setting.", ""]
    for part in parts:
        lines += [f"## {part.chain}: {part.setting}", "", f"Report {part.report}.", ""]
        lines += [f"![{title}]({file})" for chain, file, title in figures if chain == part.chain]
        lines.append("")
    return "\n".join(lines)
