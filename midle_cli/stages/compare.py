"""`midle compare`: artifacts of one kind side by side: the settings and inputs that differ, and their headline numbers.

Headline numbers per kind: demos, the episodes, frames and the range of the true theta; model, the
numbers its fit recorded (best epoch, validation log-likelihood, theta errors); policy, its
training; evaluation, the area under the theta-error curve per baseline with its 95% t-interval
over seeds (the seed is the unit, as in the report); report, the verdict of each hypothesis.
Nothing is written.
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple

from midle_cli.artifacts import Artifact, Store, evaluation_io, inspect
from midle_cli.artifacts.schemas import read_json
from midle_cli.errors import UsageError

STATS = "meta/stats.json"


class Comparison(NamedTuple):
    """What differs between artifacts of one kind, and their numbers; every list has one entry per artifact."""

    kind: str
    ids: list[str]
    settings: dict[str, list[Any]]
    """Only the settings (section.key) whose values differ."""
    lineage: dict[str, list[str | None]]
    """Only the inputs (by role) that differ."""
    results: dict[str, list[Any]]
    """Headline numbers (for an evaluation: {"auc <baseline>": [{mean, low, high, seeds} | None, ...]})."""

    def as_json(self) -> dict[str, Any]:
        """The --json form."""
        return self._asdict()


def run(store: Store, refs: list[str], kind: str | None = None) -> Comparison:
    """Compare the artifacts named by ``refs`` (two or more, all of one kind)."""
    if len(refs) < 2:
        raise UsageError(f"compare needs two or more artifacts, got {len(refs)}; fix: midle compare REF REF [REF...]")
    arts = [inspect.find_any(store, ref, kind) for ref in refs]
    kinds = sorted({a.kind for a in arts})
    if len(kinds) > 1:
        named = ", ".join(f"{r} ({a.kind})" for r, a in zip(refs, arts))
        raise UsageError(f"compare needs artifacts of one kind, got {named}; fix: give artifacts of one kind (--kind K)")
    return Comparison(kinds[0], [a.id for a in arts], _differing([_settings(a) for a in arts]),
                      _differing([_inputs(a) for a in arts]), _results(kinds[0], arts))


def _settings(art: Artifact) -> dict[str, Any]:
    out = {}
    for section, table in art.manifest["config"].items():
        for key, value in (table.items() if isinstance(table, dict) else []):
            out[f"{section}.{key}"] = value
    return out


def _inputs(art: Artifact) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for i in art.manifest["inputs"]:
        role = i.get("role") or i["kind"]
        out[role] = i["id"] if role not in out else f"{out[role]},{i['id']}"
    for raw in art.manifest["raw_inputs"]:
        out[f"file {raw['path']}"] = raw["sha256"][:12]
    return out


def _differing(maps: list[dict[str, Any]]) -> dict[str, list[Any]]:
    keys = sorted({k for m in maps for k in m})
    return {k: [m.get(k) for m in maps] for k in keys if len({json.dumps(m.get(k), sort_keys=True) for m in maps}) > 1}


def _results(kind: str, arts: list[Artifact]) -> dict[str, list[Any]]:
    rows = [_headline(kind, a) for a in arts]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return {k: [r.get(k) for r in rows] for k in keys}


def _headline(kind: str, art: Artifact) -> dict[str, Any]:
    summary = art.manifest["summary"]
    if kind == "demos":
        return {"episodes": summary.get("episodes"), "frames": summary.get("frames"), **_theta_range(art)}
    if kind == "evaluation":
        return _auc(art)
    if kind == "report":
        return {f"verdict {h}": v for h, v in summary.get("verdicts", {}).items()}
    return {k: v for k, v in summary.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}


def _theta_range(art: Artifact) -> dict[str, Any]:
    """The range of the true theta over every frame, per entry, from the dataset's statistics (none for real logs)."""
    stats = read_json(art.path / STATS, "the demos' statistics", "re-run the stage that made it")
    theta = stats.get("learner.theta")
    if not theta:
        return {"theta range": None}
    return {"theta range": [[round(lo, 6), round(hi, 6)] for lo, hi in zip(theta["min"], theta["max"])]}


def _auc(art: Artifact) -> dict[str, Any]:
    """Per baseline: the theta-error AUC's mean over seeds (each seed the mean of its episodes) with the 95% t-interval."""
    import numpy as np

    from midle_cli.reporting.statistics import mean_ci  # scipy loads only when evaluations are compared

    episodes = evaluation_io.read(art.path).episodes.to_pydict()
    per_seed: dict[str, dict[int, list[float]]] = {}
    for baseline, seed, auc in zip(episodes["baseline"], episodes["seed"], episodes["theta_error_auc"]):
        per_seed.setdefault(baseline, {}).setdefault(seed, []).append(auc)
    out: dict[str, Any] = {}
    for baseline, seeds in per_seed.items():
        mean, low, high = mean_ci(np.array([np.mean(v) for v in seeds.values()]))
        out[f"auc {baseline}"] = {"mean": mean, "low": low, "high": high, "seeds": len(seeds)}
    return out


def cell(value: Any, width: int = 60) -> str:
    """A compact text form of one value of the table (long values cut to ``width`` characters; --json has them whole)."""
    if value is None:
        return "-"
    if isinstance(value, dict) and "mean" in value:
        if value["low"] is None:
            return f"{value['mean']:.4g} (n={value['seeds']})"
        return f"{value['mean']:.4g} [{value['low']:.4g}, {value['high']:.4g}]"
    if isinstance(value, float):
        return f"{value:.4g}"
    text = value if isinstance(value, str) and value else json.dumps(value)
    return text if len(text) <= width else text[: width - 3] + "..."
