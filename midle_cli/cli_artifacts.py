"""The artifact commands of `midle`: ls, show, verify, gc, tag, untag and compare.

Each command is thin: open the store, call ``artifacts``, print a table or ``--json``. They are
registered at the top level of the `midle` app (``app.add_typer(artifacts_app)``).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from midle_cli.cli_common import Commands, JsonOpt, StoreOpt, check_non_negative, emit, open_store, print_table
from midle_cli.errors import ArtifactError, one_line

artifacts_app = Commands()
KindOpt = typer.Option(None, "--kind", help="Kind to look in: demos, model, policy, evaluation or report (default: every kind).")


@artifacts_app.command()
def gc(
    keep: int = typer.Option(None, "--keep", help="Also keep the N newest artifacts of each kind (and their inputs) [default: 0]."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List what would be removed; remove nothing."),
    wait: float = typer.Option(None, "--wait", help="Seconds to wait while a pipeline holds the store; then exit 4 [default: 0]."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Remove the artifacts that no kind's latest and no tag needs (directly or as an input of an input), never one that is needed.

    Example: midle gc --dry-run   |   midle gc --keep 2
    """
    from midle_cli.artifacts import gc as collector

    check_non_negative("--wait", wait)
    check_non_negative("--keep", keep)
    found = collector.collect(open_store(store), keep or 0, dry_run=dry_run, wait=wait or 0.0)
    for warning in found.warnings:
        typer.echo(f"midle: warning: {one_line(warning)}", err=True)
    emit(found.as_json(dry_run), as_json, found.text(dry_run))


@artifacts_app.command("ls")
def list_artifacts(
    kind: str = typer.Option(None, "--kind", help="Only this kind (demos, model, policy, evaluation, report)."),
    where: list[str] = typer.Option(None, "--where", help="Only artifacts with KEY=VALUE: task, stage, a summary entry or a setting "
                                    "such as fit.epochs (repeatable: all must hold)."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """List the artifacts in a store, newest last, with their tags; * marks each kind's latest.

    Example: midle ls --kind model --where task=robot-arm
    """
    from midle_cli.artifacts import inspect

    opened = open_store(store)
    rows = inspect.listing(opened, kind, list(where or []))
    if as_json:
        emit({"artifacts": rows}, True, "")
        return
    if not rows:
        typer.echo("no artifacts" if opened.root.is_dir() else f"no store at {one_line(str(opened.root))}", err=True)
        return
    table = [[r["kind"], r["id"], ",".join(r["tags"]), r["created"].replace("T", " ")[:19], inspect.one_line(r["kind"], r["summary"]),
              "*" if r["latest"] else ""] for r in rows]
    print_table(["kind", "id", "tags", "created", "summary", "latest"], table)


@artifacts_app.command()
def show(
    ref: str = typer.Argument(..., help="Artifact id, unique id prefix, tag, 'latest' (with --kind) or folder path."),
    kind: str = KindOpt,
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Print an artifact's manifest, its tags and its lineage tree.

    Example: midle show 3f9a2c --kind demos   |   midle show best-g1
    """
    from midle_cli.artifacts import inspect, tags

    opened = open_store(store)
    art = inspect.find_any(opened, ref, kind)
    tree = inspect.lineage(opened, art)
    named = tags.by_artifact(opened).get((art.kind, art.id), [])
    if as_json:
        emit({"manifest": art.manifest, "lineage": tree, "tags": named}, True, "")
        return
    typer.echo(json.dumps(art.manifest, indent=2, sort_keys=True))
    typer.echo(f"tags: {', '.join(named) or '(none)'}")
    typer.echo("lineage:")
    for line in inspect.render_tree(tree):
        typer.echo(line)
    trust = art.manifest.get("summary", {}).get("trust")
    if isinstance(trust, str):  # a model's or predictions' verdict on theta^ (its checks: model.json / info.json trust)
        typer.echo(f"trust: {trust}")


@artifacts_app.command()
def verify(
    ref: str = typer.Argument(None, help="Artifact id, prefix or tag (default: every artifact in the store)."),
    kind: str = typer.Option(None, "--kind", help="Kind to look in."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Check manifests, file hashes, lineage and tags; exit 4 naming every bad file.

    Example: midle verify   (the whole store)   |   midle verify 3f9a2c
    """
    from midle_cli.artifacts import inspect

    opened = open_store(store)
    if not opened.root.is_dir():
        raise ArtifactError(f"store {opened.root} does not exist; fix: give the store's folder with --store or MIDLE_STORE")
    checked, problems = inspect.verify(opened, ref, kind)
    if as_json:
        emit({"checked": checked, "ok": not problems, "problems": problems}, True, "")
    else:
        for p in problems:
            typer.echo(f"midle: error: {one_line(p)}", err=True)
        typer.echo(f"{len(checked)} artifact(s) checked, {len(problems)} problem(s)")
    if problems:
        raise typer.Exit(4)


@artifacts_app.command()
def tag(
    name: str = typer.Argument(..., help="The tag: letters, digits, '.', '_', '-', with one character that is not a hex digit."),
    ref: str = typer.Argument(..., help="The artifact: id, unique id prefix, another tag, 'latest' (with --kind) or folder."),
    kind: str = KindOpt,
    force: bool = typer.Option(False, "--force", help="Move the tag when it already names another artifact."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Name an artifact: the tag works wherever an artifact reference does, and gc keeps it with its whole lineage.

    Example: midle tag best-g1 3f9a2c   |   midle fit --init-from best-g1   |   midle tag paper-lander latest --kind report
    """
    from midle_cli.artifacts import inspect, tags

    opened = open_store(store)
    art = inspect.find_any(opened, ref, kind)
    old = tags.write(opened, name, art, force=force)
    moved = f" (was {old.kind} {old.id})" if old is not None and (old.kind, old.id) != (art.kind, art.id) else ""
    emit({"tag": name, "kind": art.kind, "id": art.id, "previous": old._asdict() if old else None}, as_json,
         f"tag {name} -> {art.kind} {art.id}{moved}")


@artifacts_app.command()
def untag(
    name: str = typer.Argument(..., help="The tag to remove (the artifact stays)."),
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Remove a tag; the artifact stays, and gc may remove it once nothing else needs it.

    Example: midle untag best-g1
    """
    from midle_cli.artifacts import tags

    old = tags.remove(open_store(store), name)
    was = f"{old.kind} {old.id}" if old else "unreadable"
    emit({"tag": name, "kind": old and old.kind, "id": old and old.id}, as_json, f"removed tag {name} (was {was})")


@artifacts_app.command()
def compare(
    refs: list[str] = typer.Argument(..., help="Two or more artifacts of one kind: ids, prefixes, tags or folders."),
    kind: str = KindOpt,
    store: Path = StoreOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Artifacts of one kind side by side: the settings and inputs that differ, and their headline numbers.

    Example: midle compare 3f9a best-g1   |   midle compare EVAL_A EVAL_B --json   (AUC per baseline with 95% CIs)
    """
    from midle_cli.stages import compare as stage

    found = stage.run(open_store(store), list(refs), kind)
    if as_json:
        emit(found.as_json(), True, "")
        return
    headers = ["", *found.ids]
    sections = [("settings that differ", found.settings), ("inputs that differ", found.lineage), (f"{found.kind} results", found.results)]
    for title, table in sections:
        rows = [[key, *(stage.cell(v) for v in values)] for key, values in table.items()]
        if rows:
            print_table(headers, rows, title=title)
        else:
            typer.echo(f"{title}: none")
