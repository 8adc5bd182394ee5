"""The report's content as a list of blocks (headings, paragraphs, tables, figures), read from stats.json.

report.md and report.html are two renderings of the same blocks (``render``), so both say the same
thing; every number in them is taken from the stats object, never recomputed.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from midle_cli.reporting.figures import FigureFile


class Block(NamedTuple):
    """One piece of the document: kind is heading, text, list, table or figure."""

    kind: str
    text: str = ""
    rows: tuple[tuple[str, ...], ...] = ()  # table: header first; list: one item per row
    figure: FigureFile | None = None
    level: int = 2


PEOPLE_WORDS = {"demos": "each evaluated person's theta_0 drawn with the demos' spread (evaluate.people = demos)",
                "prior": "every evaluated person at the task's theta_0 (evaluate.people = prior)"}
"""How the evaluation section says who was evaluated."""


def fmt(value: Any, digits: int = 4) -> str:
    """A number for a table: 4 significant digits, '—' for none."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def effect_text(effect: dict[str, Any] | None) -> str:
    """'estimate [low, high]' of an effect."""
    if not effect or effect.get("estimate") is None:
        return "—"
    return f"{fmt(effect['estimate'])} [{fmt(effect['ci_low'])}, {fmt(effect['ci_high'])}]"


def spread_text(spread: dict[str, Any] | None) -> str:
    """The Oracle's own spread across its seeds in words (statistics.spread), '—' for none."""
    if not spread:
        return "—"
    return (f"std {spread['std_rel']:.1%} of its mean across its {spread['seeds']} seeds, 10-90 % of seeds at "
            f"{spread['p10_rel']:.2f}-{spread['p90_rel']:.2f}x its mean, standard error of its mean {spread['sem_rel']:.1%}")


def hypothesis_rows(stats: dict[str, Any]) -> tuple[tuple[str, ...], ...]:
    """The hypothesis table: header, then one row per hypothesis."""
    rows: list[tuple[str, ...]] = [("", "verdict", "test", "effect [95% CI]", "statistic", "df", "p", "n")]
    for h in stats["hypotheses"]:
        test = h["tests"][0]["name"] if h["tests"] else "—"
        rows.append((h["id"], h["verdict"], test, effect_text(h["effect"]), fmt(h["statistic"]), fmt(h["df"]), fmt(h["p_value"], 3),
                     fmt(h["n"])))
    return tuple(rows)


def _hypotheses(stats: dict[str, Any]) -> list[Block]:
    c = stats["criteria"]
    blocks = [Block("heading", "Hypotheses"), Block("table", rows=hypothesis_rows(stats)),
              Block("text", f"Criteria fixed in advance: every one-sided test at alpha = {c['alpha']}, intervals at "
                            f"{c['confidence']:.0%}, Active Teach / Oracle theta-error AUC ratio <= {c['oracle_ratio_max']}, "
                            f"effort ratio last / first quarter < {c['effort_ratio_max']}. The first test of each hypothesis is "
                            "shown; every test and criterion is in stats.json.")]
    items = []
    for h in stats["hypotheses"]:
        extra = "".join(f" {t['name']}: p = {fmt(t['p_value'], 3)}, effect {effect_text(t['effect'])}." for t in h["tests"][1:])
        if h.get("per_evaluation"):
            extra += " Each evaluation: " + "; ".join(f"{e['evaluation']} {e['verdict']} (p = {fmt(e['p_value'], 3)})"
                                                      for e in h["per_evaluation"]) + "."
        if h.get("oracle_spread"):
            extra += f" The Oracle's own theta-error AUC per seed (the reference of the ratio): {spread_text(h['oracle_spread'])}."
        items.append((f"**{h['id']}** ({h['verdict']}) {h['claim']} Tested as: {h['operationalisation'] or '—'}. "
                      f"Verdict: {h['reason']}.{extra}",))
    blocks.append(Block("list", rows=tuple(items)))
    return blocks


def _evaluation(ev: dict[str, Any], figures: list[FigureFile]) -> list[Block]:
    blocks = [Block("heading", f"Simulated study: evaluation {ev['id']}"),
              Block("text", f"Task {ev['task']} ({ev['family']}), learner {ev['learner'] or 'unknown'}, {ev['physics'] or 'linear'} "
                            f"physics, {ev['steps']} steps per episode; baselines present: {', '.join(ev['baselines'])}; "
                            f"{PEOPLE_WORDS.get(ev.get('people', 'prior'), ev.get('people'))}.")]
    if ev["missing_baselines"]:
        blocks.append(Block("text", f"Missing baselines: {', '.join(ev['missing_baselines'])} (the hypotheses that need them are "
                                    "not testable)."))
    header = ("baseline", "seeds", "episodes", "θ-error AUC", "final θ error", "effort 1st quarter", "effort last quarter",
              "task cost", "return")
    rows = [header]
    for row in ev["summary"]:
        m = row["metrics"]
        rows.append((row["baseline"], fmt(row["seeds"]), fmt(row["episodes"]),
                     *(f"{fmt(m[k]['mean'])} ± {fmt(m[k]['std'])}" for k in ("theta_error_auc", "final_theta_error",
                       "effort_first_quarter", "effort_last_quarter", "task_cost_total", "return"))))
    blocks += [Block("table", rows=tuple(rows)),
               Block("text", "Mean ± standard deviation across seeds of each seed's mean over its episodes.")]
    return blocks + [Block("figure", figure=f) for f in figures]


def _fit(fit: dict[str, Any], figures: list[FigureFile]) -> list[Block]:
    text = (f"Task {fit['task']}, {fit['epochs']} epochs, best epoch {fit['best_epoch']}: validation log-likelihood per step "
            f"{fmt(fit['val_loglik_epoch0'])} at epoch 0, {fmt(fit['val_loglik_best'])} at the best epoch; theta error "
            f"{fmt(fit['theta_error_epoch0'])} → {fmt(fit['theta_error_best'])} (reference predictor "
            f"{fmt(fit['theta_error_reference_best'])}), over {fit['validation_episodes']} validation episodes.")
    response = fit.get("response")
    if response:
        pairs = ", ".join(f"{n} {fmt(response['slope'][n])} / {fmt(response['correlation'][n])}" for n in response["slope"])
        text += (f" Response to the robot ({response['episodes']} held-out episodes of the {response['robot']} robot, demos made by "
                 f"{response['demos_robot']}; slope / correlation of predicted against true change of theta over an episode): {pairs}.")
    ensemble = fit.get("ensemble")
    if ensemble:
        spread = ", ".join(f"{n} {fmt(v)}" for n, v in ensemble["disagreement"].items())
        text += (f" An ensemble of {ensemble['members']} members ({ensemble['resample']}; best epochs "
                 f"{', '.join(str(b) for b in ensemble['best_epochs'])}); theta^_t is their mean; the members' disagreement "
                 f"(standard deviation of theta^_t, mean over validation frames): {spread}.")
    return [Block("heading", f"Fit: model {fit['id']}"), Block("text", text)] + _selection(fit.get("selection")) + \
        [Block("figure", figure=f) for f in figures]


def _selection(selection: dict[str, Any] | None) -> list[Block]:
    """fit.arch=auto's candidates: each one's held-out score as the robot reads theta^, and the choice with its reason."""
    if not selection:
        return []
    rows: list[tuple[str, ...]] = [("form", "start", "held-out log-lik. per command", "read by", "theta error",
                                    "step against the evidence")]
    for r in selection["candidates"]:
        if "left_out" in r:
            rows.append((r["form"], r["start"], "left out", r["left_out"], "—", "—"))
            continue
        rows.append((r["form"], r["start"], fmt(r["heldout_loglik"]), r["read_by"], fmt(r["theta_error"]),
                     ", ".join(r["gain_against_evidence"]) or "none"))
    return [Block("text", f"f_phi's form was chosen from the data (fit.arch = auto): {selection['reason']}."),
            Block("table", rows=tuple(rows))]


def _model_blocks(fit: dict[str, Any], detail: str) -> list[Block]:
    """One fitted user-study model: its label and specification, its terms, its warnings."""
    terms = [("term", "F", "df", "p")] + [(t["term"], fmt(t["F"]), f"{fmt(t['df_num'])}, {fmt(t['df_denom'])}", fmt(t["p_value"], 3))
                                          for t in fit["terms"]]
    out = [Block("text", f"{fit['label'][0].upper()}{fit['label'][1:]}. {fit['model']}: {fit['formula']}, {fit['n_obs']} observations, "
                         f"{detail}."), Block("table", rows=tuple(terms))]
    if fit["warnings"]:
        out.append(Block("text", "Model warnings: " + "; ".join(fit["warnings"]) + "."))
    return out


def _participants(p: dict[str, Any], figures: list[FigureFile]) -> list[Block]:
    """theta^_t per participant: the figure, then one row per episode with its fit against a constant theta."""
    blocks = [Block("heading", "θ^_t per participant"),
              Block("text", f"Demos {p['demos']}, participants {', '.join(p['participants']) or '(none named)'}; f_phi's "
                            f"log-likelihood per step {fmt(p['loglik_per_step'])} against {fmt(p['constant_loglik_per_step'])} "
                            f"under the constant θ = {', '.join(fmt(v) for v in p['constant_theta'])} ({p['constant_theta_is']}); "
                            f"{p['flagged']} of {len(p['episodes'])} episodes fit worse than the constant θ.")]
    blocks += [Block("figure", figure=f) for f in figures]
    names = ", ".join(p["theta_names"])
    rows = [("episode", "participant", "condition", "frames", "log-lik/step", "constant θ", "flag", f"θ^ first → last ({names})")]
    rows += [(str(e["episode"]), e["participant"], e["condition"], str(e["frames"]), fmt(e["loglik_per_step"]),
              fmt(e["constant_loglik_per_step"]), "worse" if e["worse_than_constant"] else "",
              f"{', '.join(fmt(v) for v in e['theta_hat_first'])} → {', '.join(fmt(v) for v in e['theta_hat_last'])}")
             for e in p["episodes"]]
    return blocks + [Block("table", rows=tuple(rows))]


def _trust(trust: dict[str, Any], demos: str) -> list[Block]:
    """Whether theta^ can be trusted on the demos: the verdict, then one row per check."""
    rows = [("check", "result", "what it found", "fix")]
    rows += [(c["name"], c["status"], c["detail"], c["advice"] or "") for c in trust["checks"]]
    return [Block("heading", "Can θ^ be trusted?"),
            Block("text", f"Demos {demos}, {trust['episodes']} episodes ({trust['heldout_episodes']} held out from the fit), "
                          f"{trust['frames']} frames. **{trust['verdict'][0].upper()}{trust['verdict'][1:]}.**"),
            Block("table", rows=tuple(rows))]


def _study(study: dict[str, Any], figures: list[FigureFile]) -> list[Block]:
    blocks = [Block("heading", "User study (real-data analysis)")]
    if study["status"] != "analysed":
        return blocks + [Block("text", f"Skipped: {study['reason']}.")]
    blocks.append(Block("text", f"Demos {study['demos']}: {study['episodes']} episodes ({study['excluded_episodes']} without a "
                                f"strategy left out), strategies {', '.join(study['strategies'])}, dynamics "
                                f"{', '.join(study['dynamics'])}; measure {study['measure']}; unit: {study['unit']} "
                                f"({study['units']} units)."))
    rows = [("strategy", "stage", "mean", "95% CI", "n")]
    rows += [(c["strategy"], c["stage"], fmt(c["mean"]), f"[{fmt(c['ci_low'])}, {fmt(c['ci_high'])}]", fmt(c["n"]))
             for c in study["cells"]]
    blocks.append(Block("table", rows=tuple(rows)))
    rm, paper = study["repeated_measures"], study["anova"]
    if study["reason"]:
        blocks.append(Block("text", f"{'No model fitted' if rm is None and paper is None else 'Note'}: {study['reason']}."))
    if rm is not None:
        variances = ", ".join(f"{k} {fmt(v)}" for k, v in rm["variance_components"].items()) or "none"
        effect = rm["interaction_effect"]
        blocks += _model_blocks(rm, f"{rm['n_participants']} participants, {rm['n_dynamics']} dynamics level(s); random-intercept "
                                    f"variances: {variances}; stage change under active-teaching minus no-teaching "
                                    f"{fmt(effect['estimate'])} [{fmt(effect['ci_low'])}, {fmt(effect['ci_high'])}]")
    if paper is not None:
        blocks += _model_blocks(paper, f"{paper['n_groups']} dynamics level(s); random-intercept variance "
                                       f"{fmt(paper['random_effect_variance'])}")
    return blocks + [Block("figure", figure=f) for f in figures]


def _rounds(rounds: list[dict[str, Any]]) -> list[Block]:
    """The Dyna rounds: per round, f_phi's response to another robot and each baseline's theta-error AUC."""
    baselines = list(dict.fromkeys(b for r in rounds for b in r["theta_error_auc"]))
    names = list(dict.fromkeys(n for r in rounds if r["response"] for n in r["response"]["slope"]))
    rows: list[tuple[str, ...]] = [("round", "model", *(f"response {n} slope / corr" for n in names),
                                    *(f"AUC {b}" for b in baselines), "f_phi baseline / oracle", "oracle's own spread")]
    for r in rounds:
        resp = r["response"]
        pairs = [f"{fmt(resp['slope'][n])} / {fmt(resp['correlation'][n])}" if resp else "—" for n in names]
        rows.append((str(r["round"]), r["model"], *pairs, *(fmt(r["theta_error_auc"].get(b)) for b in baselines), fmt(r["oracle_ratio"]),
                     spread_text(r.get("oracle_spread"))))
    text = ("Round 1 fits f_phi to the demos; each later round rolls out the last round's policy that plans with f_phi, "
            "fine-tunes f_phi on the demos and every round's rollouts, trains that policy again and evaluates it against the "
            "true learner (the other baselines keep their first-round policies). Theta-error AUC: mean over seeds; the "
            "Oracle's own spread: its per-seed AUC relative to its mean.")
    return [Block("heading", "Dyna rounds"), Block("text", text), Block("table", rows=tuple(rows))]


def blocks(stats: dict[str, Any]) -> list[Block]:
    """The whole document: title, inputs, hypotheses, then one section per input, then notes; for real data (participants
    without an evaluation) the trust in theta^ and the participants come before the hypotheses."""
    figures: dict[str, list[FigureFile]] = {}
    for f in stats["figures"]:
        figures.setdefault(f["section"], []).append(FigureFile(f["file"], f["title"], f["caption"]))
    inputs = ", ".join(f"{kind} {ref}" for kind, ref in stats["inputs"].items() if ref) or "none"
    out = [Block("heading", f"midle report {stats['id']}", level=1), Block("text", f"Inputs: {inputs}. midle {stats['version']}.")]
    people = stats.get("participants")
    if people and not stats["evaluation"]:  # real data: whether theta^ holds, and the people, before hypotheses it cannot test
        if people.get("trust"):
            out += _trust(people["trust"], people["demos"])
        out += _participants(people, figures.get("participants", []))
    out += _hypotheses(stats)
    if stats["evaluation"]:
        out += _evaluation(stats["evaluation"], figures.get("evaluation", []))
    if stats["fit"]:
        out += _fit(stats["fit"], figures.get("fit", []))
    if stats.get("rounds"):
        out += _rounds(stats["rounds"])
    if stats["demos"]:
        d = stats["demos"]
        out += [Block("heading", f"Demos {d['id']}"),
                Block("text", f"Task {d['task']}, {d['episodes']} episodes, {d['frames']} frames, true theta recorded: "
                              f"{fmt(d['ground_truth'])}.")] + [Block("figure", figure=f) for f in figures.get("demos", [])]
    if people and stats["evaluation"]:
        if people.get("trust"):
            out += _trust(people["trust"], people["demos"])
        out += _participants(people, figures.get("participants", []))
    if stats["user_study"]:
        out += _study(stats["user_study"], figures.get("user_study", []))
    if stats["notes"]:
        out += [Block("heading", "Notes"), Block("list", rows=tuple((n,) for n in stats["notes"]))]
    return out
