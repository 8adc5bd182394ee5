"""`midle report`: statistics, figures and hypothesis verdicts from an evaluation, a model and demos.

Any of the three inputs may be absent; with none named, the latest artifact of each kind that
exists is used. The report's id derives from the input ids and the config, so re-running on the
same inputs is up to date. stats.json is checked against schemas/report.schema.json before
anything is published.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from midle_cli import __version__
from midle_cli.artifacts import Artifact, Store, evaluation_io, model_io, report_io
from midle_cli.artifacts import demos as demos_io
from midle_cli.artifacts.manifest import artifact_id
from midle_cli.artifacts.policy_curve import read_curve
from midle_cli.config import ReportConfig, resolve_stage
from midle_cli.errors import ArtifactError, InvalidInputError, UsageError
from midle_cli.settings import Layers, Resolved
from midle_cli.stages.common import StageResult, existing, holds_inputs

if TYPE_CHECKING:
    from midle_cli.reporting import sections
    from midle_cli.reporting.tables import EvaluationTables, FitTables

STAGE = "report"
KIND = "report"
INPUT_KINDS = ("evaluation", "model", "demos")


def resolve_settings(layers: Layers) -> Resolved[ReportConfig]:
    """The stage's settings from these layers (a report has no task of its own)."""
    return resolve_stage(ReportConfig, layers)


def choose_inputs(store: Store, refs: dict[str, str | None]) -> dict[str, str]:
    """The inputs named, or with none named the latest of each kind; a usage error when there is nothing."""
    named = {k: v for k, v in refs.items() if v is not None}
    if named:
        return named
    latest = {k: str(store.latest_id(k)) for k in INPUT_KINDS if store.latest_id(k) is not None}
    if not latest:
        raise UsageError(f"nothing to report: store {store.root} holds no evaluation, model or demos artifact; "
                         "fix: run `midle simulate` (and `midle fit`), or give --evaluation/--model/--demos, or --store")
    return latest


@holds_inputs
def run(cfg: ReportConfig, store: Store, *, evaluation: str | Sequence[str] | None = None, model: str | None = None,
        demos: str | None = None, rounds: list[dict[str, Any]] | None = None, force: bool = False) -> StageResult:
    """Build and publish the report artifact (or find it up to date); several evaluations are pooled (reporting/pooling.py);
    ``rounds`` ({round, model, evaluation} each) adds the Dyna rounds table."""
    evaluations = [evaluation] if isinstance(evaluation, str) else list(evaluation or [])
    chosen = choose_inputs(store, {"evaluation": evaluations[0] if evaluations else None, "model": model, "demos": demos})
    arts = {kind: store.load(kind, ref) for kind, ref in chosen.items()}
    pooled = [store.load("evaluation", ref) for ref in evaluations[1:]]
    if any(a.id == arts["evaluation"].id for a in pooled) or len({a.id for a in pooled}) < len(pooled):
        raise UsageError(f"--evaluation names one evaluation twice ({', '.join(evaluations)}); fix: give each evaluation once")
    ids = _ids(arts, pooled)
    inputs = _lineage(store, ids, rounds)
    config = {STAGE: dataclasses.asdict(cfg)}
    aid = report_id(cfg, store, ids, rounds)
    found = existing(store, KIND, aid, force)
    if found is not None:
        return found
    with store.writer(KIND, aid) as folder:
        stats = build(aid, cfg, store, arts, folder, pooled)
        if rounds:
            stats["rounds"] = dyna_rounds(store, rounds)
        _write(stats, cfg, folder)
        summary = {"verdicts": {h["id"]: h["verdict"] for h in stats["hypotheses"]}, "figures": len(stats["figures"]),
                   "inputs": {k: a.id for k, a in arts.items()}}
        if pooled:
            summary["pooled_evaluations"] = [arts["evaluation"].id, *(a.id for a in pooled)]
        if rounds:
            summary["rounds_oracle_ratio"] = [r["oracle_ratio"] for r in stats["rounds"]]
        planned = planning_times([arts["evaluation"], *pooled]) if "evaluation" in arts else {}
        art, _ = store.publish(folder, kind=KIND, id=aid, stage=STAGE, config=config, inputs=inputs, summary=summary,
                               measured={"plan_ms": planned} if planned else None, force=force)
    return StageResult(art, False, summary)


def planning_times(evaluations: Sequence[Artifact]) -> dict[str, dict[str, float]]:
    """{evaluation id: {baseline: mean ms per episode-step}} from each evaluation manifest's ``measured.plan_ms``.

    Wall times differ from run to run under the same id, so the report keeps them out of its files
    (report.md, stats.json, and so every id downstream): its manifest's ``measured`` and the terminal show them.
    """
    out: dict[str, dict[str, float]] = {}
    for art in evaluations:
        planned = (art.manifest.get("measured") or {}).get("plan_ms") or {}
        if planned:
            out[art.id] = {b: round(sum(v) / len(v), 6) for b, v in sorted(planned.items()) if v}
    return out


def planning_lines(art: Artifact) -> list[str]:
    """The planning times a report's manifest holds, one line per evaluation, for the terminal (none without a planner)."""
    planned = (art.manifest.get("measured") or {}).get("plan_ms") or {}
    return [f"planning time per episode-step in evaluation {eid} (mean over the steps, measured while evaluating; not part "
            f"of the report's files): " + ", ".join(f"{b} {ms:.2f} ms" for b, ms in times.items())
            for eid, times in planned.items()]


def _ids(arts: dict[str, Artifact], pooled: list[Artifact]) -> dict[str, str | list[str]]:
    """{kind: id}, with the evaluation a list of ids when several are pooled."""
    ids: dict[str, str | list[str]] = {kind: art.id for kind, art in arts.items()}
    if pooled:
        ids["evaluation"] = [arts["evaluation"].id, *(a.id for a in pooled)]
    return ids


def _lineage(store: Store, ids: dict[str, str | list[str]], rounds: list[dict[str, Any]] | None = None) -> list[dict[str, str]]:
    out = []
    for kind in INPUT_KINDS:
        refs = ids.get(kind)
        for ref in [refs] if isinstance(refs, str) else refs or []:
            out.append(store.input_record(kind, ref, kind))
    return out + [store.input_record(kind, r[kind], f"round {r['round']} {kind}") for r in rounds or [] for kind in ("model", "evaluation")]


def report_id(cfg: ReportConfig, store: Store, ids: dict[str, str | list[str]], rounds: list[dict[str, Any]] | None = None) -> str:
    """The id a report of these inputs ({kind: artifact id}, evaluation a list when pooled; Dyna rounds) with this config has."""
    return artifact_id(KIND, STAGE, {STAGE: dataclasses.asdict(cfg)}, _lineage(store, ids, rounds), [])


def dyna_rounds(store: Store, rounds: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per Dyna round: its model's response metric and disagreement, and each baseline's theta-error AUC in its evaluation."""
    out = []
    for r in rounds:
        meta = model_io.read_meta(store.load("model", r["model"]).path)
        summary = store.load("evaluation", r["evaluation"]).record.summary
        auc = {b: v["theta_error_auc"] for b, v in summary.items() if isinstance(v, dict) and "theta_error_auc" in v}
        learning = next((b for b in ("active-teach", "learning-assist") if b in auc), None)
        ratio = auc[learning] / auc["oracle"] if learning and auc.get("oracle") else None
        response = meta.get("response")
        out.append({"round": r["round"], "model": r["model"], "evaluation": r["evaluation"],
                    "response": {k: response[k] for k in ("slope", "correlation")} if response else None,
                    "disagreement": meta.get("ensemble", {}).get("disagreement"), "theta_error_auc": auc,
                    "oracle_ratio": ratio, "oracle_spread": _oracle_spread(store, r["evaluation"]) if ratio is not None else None})
    return out


def _oracle_spread(store: Store, evaluation: str) -> dict[str, Any] | None:
    """The Oracle's per-seed theta-error AUC in one evaluation, relative to its mean (reporting.statistics.spread)."""
    from midle_cli.reporting.statistics import spread

    ev = read_evaluation(store.load("evaluation", evaluation))
    return spread(ev.per_seed("oracle", "theta_error_auc").to_numpy())


def build(aid: str, cfg: ReportConfig, store: Store, arts: dict[str, Artifact], folder: Path,
          pooled: Sequence[Artifact] = ()) -> dict[str, Any]:
    """The stats object; figures are drawn into ``folder`` on the way; ``pooled``: more evaluations, pooled with arts' one."""
    # scipy, matplotlib and pandas take seconds to import: only a report that is built pays for them
    from midle_cli.reporting import hypotheses, pooling, realdata, sections
    from midle_cli.reporting.figures import fit_figure, ppo_curve_figure
    from midle_cli.reporting.statistics import criteria

    draw = any(f in cfg.formats for f in ("md", "html"))
    parts: list[sections.Section] = []
    evs = [read_evaluation(a) for a in ([arts["evaluation"], *pooled] if "evaluation" in arts else [])]
    if len(evs) > 1:
        pooling.check_poolable(evs)
    ev = (pooling.concat(evs) if len(evs) > 1 else evs[0]) if evs else None
    fit, model_part = (read_fit(arts["model"]) if "model" in arts else (None, None))
    stats: dict[str, Any] = {"format_version": 1, "id": aid, "version": __version__, "inputs": {k: None for k in INPUT_KINDS},
                             "criteria": criteria(), "evaluation": None, "fit": None, "demos": None, "user_study": None,
                             "participants": None, "pooled": None}
    stats["inputs"].update({k: a.id for k, a in arts.items()})
    if len(evs) > 1:
        stats["pooled"] = {"evaluations": [e.id for e in evs], "rule": pooling.RULE}
    if ev is not None:
        parts.append(sections.evaluation(ev, cfg, folder, draw))
        stats["evaluation"] = parts[-1].stats
        curves = _ppo_curves(store, evs[0].info.get("policies", {}))
        if draw and curves:
            parts.append(sections.Section(figures=[("evaluation", ppo_curve_figure(curves, folder, cfg.dpi))]))
    if fit is not None:
        stats["fit"] = fit.summary()
        if draw:
            parts.append(sections.Section(figures=[("fit", fit_figure(fit, folder, cfg.dpi))]))
    study = None
    if "demos" in arts:
        study = _demos(arts["demos"], arts.get("model"), model_part, store, cfg, folder, draw, parts, stats)
    on_evaluation = [hypotheses.h2, hypotheses.h3, hypotheses.h4, hypotheses.h5]
    decided = [pooling.pooled(h, evs) if len(evs) > 1 else h(ev) for h in on_evaluation]
    found = [hypotheses.h1(fit), *decided,
             realdata.h6(study, f"demos {arts['demos'].id}" if "demos" in arts else "demos"), hypotheses.h7()]
    stats["hypotheses"] = [h.as_json() for h in found]
    stats["figures"] = [{"section": s, **dataclasses.asdict(f)} for p in parts for s, f in p.figures]
    stats["notes"] = [n for p in parts for n in p.notes]
    return stats


def _ppo_curves(store: Store, policies: dict[str, str]) -> dict[str, tuple[str, Any]]:
    """{baseline: (policy id, curve table)} of the evaluated PPO policies still in the store that kept a curve."""
    import pandas as pd

    out: dict[str, tuple[str, Any]] = {}
    for baseline, pid in policies.items():
        art = store.find("policy", pid)
        curve = read_curve(art.path) if art is not None else None
        if curve is not None:
            out[baseline] = (pid, pd.DataFrame(curve))
    return out


def _demos(art: Artifact, model_art: Artifact | None, model_part: Any, store: Store, cfg: ReportConfig, folder: Path, draw: bool,
           parts: list[sections.Section], stats: dict[str, Any]) -> dict[str, Any] | None:
    from midle_cli.reporting import sections

    data = demos_io.read(art.path)
    stats["demos"] = sections.demos_stats(data, art.id)
    if draw and model_part is not None and stats["demos"]["ground_truth"]:
        model, meta = model_part
        fitted_on = model_art.record.input_ids(role="demos") if model_art else []
        validation = meta["episodes"]["validation"] if art.id in fitted_on else None
        parts.append(sections.theta_tracks(data, art.id, model, meta, validation, cfg, folder))
    elif not stats["demos"]["ground_truth"] and model_part is not None:
        model, meta = model_part
        index = list(data.episodes["episode_index"])
        fitted_on = model_art.record.input_ids(role="demos") if model_art else []
        heldout = [index.index(e) for e in meta["episodes"]["validation"] if e in index] if fitted_on == [art.id] else None
        parts.append(sections.participants_section(data, art.id, model, meta, cfg, folder, draw, heldout or None))
        stats["participants"] = parts[-1].stats
    elif draw and not stats["demos"]["ground_truth"]:
        parts.append(sections.Section(notes=[f"demos {art.id} carry no true theta and no model was given: no theta^_t per participant"]))
    elif draw:
        parts.append(sections.Section(notes=[f"no model was given: the true-vs-predicted theta figure of demos {art.id} needs one"]))
    parts.append(sections.user_study(data, art.id, cfg, folder, draw))
    stats["user_study"] = parts[-1].stats
    return parts[-1].stats


def read_evaluation(art: Artifact) -> EvaluationTables:
    """An evaluation artifact as tables; an empty one is invalid input."""
    from midle_cli.reporting.tables import EvaluationTables

    data = evaluation_io.read(art.path)
    steps, episodes = data.steps.to_pandas(), data.episodes.to_pandas()
    if steps.empty or episodes.empty:
        raise InvalidInputError(f"evaluation {art.id} ({art.path}) has {len(steps)} step rows and {len(episodes)} episode rows: "
                                "nothing to report; fix: re-run `midle evaluate` with at least one seed and episode")
    return EvaluationTables(art.id, steps, episodes, data.info)


def read_fit(art: Artifact) -> tuple[FitTables, tuple[Any, dict[str, Any]]]:
    """A model artifact's curve and validation tables, and the model itself (for theta predictions)."""
    import pandas as pd

    from midle_cli.reporting.tables import FitTables

    model, meta = model_io.read(art.path)
    try:
        curve, validation = model_io.read_curve(art.path), model_io.read_validation(art.path)
    except OSError as exc:
        raise ArtifactError(f"{art.path}: cannot read the model's curve or validation scores ({exc}); re-run `midle fit` --force") from None
    fit = FitTables(art.id, str(meta["task"]["name"]), pd.DataFrame(curve), pd.DataFrame(validation), int(meta["best_epoch"]),
                    meta.get("response"), meta.get("ensemble"), meta.get("selection"))
    return fit, (model, meta)


def _write(stats: dict[str, Any], cfg: ReportConfig, folder: Path) -> None:
    from midle_cli.reporting import render

    markdown = render.markdown(stats) if "md" in cfg.formats else None
    html = render.html_page(stats, folder) if "html" in cfg.formats else None
    report_io.write(folder, stats, markdown, html)
