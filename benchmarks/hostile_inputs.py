"""Hostile inputs and artifacts replayed through the real `midle` command: each must give its documented exit code in one line.

Not part of `make test` or `make bench` (it runs `midle` about a hundred times, half an hour on 2
shared cores): run it after a change to the store, the readers or the error handling::

    python benchmarks/hostile_inputs.py [--work /tmp/midle-hostile]

Each case builds what an attacker or a careless user would hand over (a pickle planted in an
artifact and resealed, a manifest path leaving the artifact, a symlink out of a dataset, settings
nested 100,000 deep, a FIFO for a log, a dataset over the row limit, ...), runs one command,
and checks: the exit code docs/exit-codes.md gives, one line on stderr without a traceback, no
build folder left in the store, and that no planted payload ran; each run's peak memory (under
1 GB) and time are measured. The cases of pointer files, task identity, budgets and the last
internal errors live in ``hostile_store.py``; those that undo what they planted then check that
`midle verify` finds the store clean; those of a full disk, a read-only store or a permission
need root (a tmpfs, a bind mount, capabilities dropped by setpriv). Prints one line per case:
held, FAILED, or skipped with the reason where this machine cannot give a case what it needs
(a skipped case is never counted as held), then the counts; exits 1 when any case fails.
Races and kills (gc against running stages, builds of another PID namespace, a kill inside a
--force republish, a kill during simulate) are the test suite's (tests/test_locks.py,
tests/test_gc.py, tests/test_simulate.py): they need timing, not a replay.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data/examples"
MIDLE = str(Path(sys.executable).with_name("midle"))
TINY = ("--task", "lunar-lander", "--set", "task.steps=4", "--episodes", "3")


class Case(NamedTuple):
    """One hostile input: how to make it, the command, and the exit code and stderr lines it must give."""

    name: str
    make: Callable[[Path], list[str]]  # builds the input under the work folder, returns the command's arguments
    code: int
    lines: int = 1  # stderr lines (verify lists every problem, one a line)
    must: str = ""  # text stderr must hold
    forbid: str = ""  # text stderr must not hold (what a file outside the store says)
    env: dict[str, str] | None = None  # variables set for the command ("{work}" is the work folder; PYTHONPATH is prepended)
    prefix: tuple[str, ...] = ()  # a command the run goes through (setpriv, to drop capabilities)
    root: bool = False  # needs root: a tmpfs, a bind mount, dropped capabilities
    interrupt: float = 0.0  # send SIGINT after this many seconds; the run must then end within INTERRUPT_S
    undo: Callable[[Path], None] | None = None  # removes what was planted in the store: then `midle verify` must be clean


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.mkdir, (self.marker,))


def midle(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([MIDLE, *args], capture_output=True, text=True, env={**os.environ, **(env or {})})


def reseal(folder: Path, rel: str | None = None) -> None:
    """Recompute a file's sha256 in the manifest, and the seal, as anyone who can write the store can."""
    sys.path.insert(0, str(ROOT))
    from midle_cli.artifacts import manifest as mf

    manifest = json.loads((folder / mf.MANIFEST).read_text())
    for entry in manifest["files"]:
        if entry["path"] == rel:
            entry.update(sha256=mf.sha256_file(folder / rel), size=(folder / rel).stat().st_size)
    manifest["seal"] = mf.seal(manifest)
    (folder / mf.MANIFEST).write_text(mf.canonical_json(manifest))


def latest(store: Path, kind: str) -> Path:
    return store / kind / (store / kind / "latest").read_text().strip()


def base_store(work: Path) -> Path:
    """A store with demos, a model and a policy of the lander (small sizes), made once and copied per case."""
    store = work / "base"
    if not (store / "policy" / "latest").is_file():
        shutil.rmtree(store, ignore_errors=True)
        for args in (("simulate", *TINY), ("fit", "--epochs", "1"), ("teach", "--timesteps", "64")):
            done = midle(*args, "--store", str(store))
            if done.returncode:
                raise SystemExit(f"building the base store failed at {args[0]}: {done.stderr.strip()}")
    return store


def copy(work: Path, name: str) -> Path:
    target = work / name / "store"
    shutil.rmtree(target.parent, ignore_errors=True)
    shutil.copytree(base_store(work), target)
    return target


def _pickle_in_weights(work: Path) -> list[str]:
    store = copy(work, "weights")
    folder = latest(store, "model")
    weights = next(p for p in folder.iterdir() if p.name.startswith("weights"))
    weights.write_bytes(pickle.dumps(_Payload(work / "weights" / "ran")))
    reseal(folder, weights.name)
    return ["teach", "--model", folder.name, "--timesteps", "64", "--store", str(store)]


def _foreign_model(work: Path) -> list[str]:
    """A copy of a model folder, its weights replaced and resealed, handed over by path under the original's id."""
    import torch

    store = copy(work, "foreign")
    folder = latest(store, "model")
    other = work / "foreign" / "elsewhere" / folder.name
    shutil.copytree(folder, other)
    weights = torch.load(other / "weights.pt", weights_only=True)
    torch.save({k: v + 1.0 if v.is_floating_point() else v for k, v in weights.items()}, other / "weights.pt")
    reseal(other, "weights.pt")
    return ["teach", "--model", str(other), "--timesteps", "64", "--store", str(store)]


def _policy_zip(work: Path) -> list[str]:
    store = copy(work, "policyzip")
    folder = latest(store, "policy")
    (folder / "policy.zip").write_bytes(pickle.dumps(_Payload(work / "policyzip" / "ran")))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"].append({"path": "policy.zip", "sha256": "0" * 64, "size": 0})
    (folder / "manifest.json").write_text(json.dumps(manifest))
    reseal(folder, "policy.zip")
    return ["evaluate", "--policy", str(folder), "--store", str(store)]


def _manifest_path(work: Path, path: str) -> list[str]:
    store = copy(work, "path" + str(abs(hash(path)) % 1000))
    folder = latest(store, "demos")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][0]["path"] = path
    (folder / "manifest.json").write_text(json.dumps(manifest))
    reseal(folder)
    return ["verify", folder.name, "--store", str(store)]


def _latest_escape(work: Path) -> list[str]:
    store = copy(work, "latest")
    aid = (store / "demos" / "latest").read_text().strip()
    (store / "demos" / "latest").write_text(f"../../outside/demos/{aid}")
    return ["fit", "--epochs", "1", "--store", str(store)]


def _manifest_body(work: Path, body: str) -> list[str]:
    store = copy(work, "body" + str(len(body)))
    folder = latest(store, "demos")
    text = (folder / "manifest.json").read_text()
    manifest = json.loads(text)
    (folder / "manifest.json").write_text(json.dumps({**manifest, "summary": {"x": 0}}).replace('"x": 0', f'"x": {body}'))
    return ["verify", folder.name, "--store", str(store)]


def _two_tampered(work: Path) -> list[str]:
    store = copy(work, "tampered")
    folder = latest(store, "demos")
    for rel in ("meta/info.json", "meta/stats.json"):
        (folder / rel).write_text((folder / rel).read_text() + " ")
    return ["verify", folder.name, "--store", str(store)]


def _symlinked_readme(work: Path) -> list[str]:
    root = work / "symlink" / "ds"
    shutil.rmtree(root.parent, ignore_errors=True)
    shutil.copytree(EXAMPLES / "lerobot/arm_v21", root)
    (work / "symlink" / "secret.txt").write_text("private\n")
    (root / "README.md").symlink_to(work / "symlink" / "secret.txt")
    return ["ingest", str(root), "--task", "robot-arm", "--store", str(work / "symlink" / "store")]


def _fifo(work: Path) -> list[str]:
    folder = work / "fifo"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    os.mkfifo(folder / "log.csv")
    return ["ingest", str(folder / "log.csv"), "--task", "robot-arm", "--mapping", str(EXAMPLES / "csv/mapping.toml"),
            "--store", str(folder / "store")]


def _over_limit(work: Path) -> list[str]:
    return ["ingest", str(EXAMPLES / "lerobot/arm_v21"), "--task", "robot-arm", "--set", "ingest.max_rows=100",
            "--store", str(work / "limit" / "store")]


def _study_newline(work: Path) -> list[str]:
    study = work / "study.toml"
    study.write_text(STUDY.replace("NAME", "x\\n2026-01-01T00:00:00Z pid 1 INFO forged"))
    return ["pipeline", "--config", str(study), "--store", str(work / "study-store"), "--dry-run"]


def _deep_config(work: Path) -> list[str]:
    config = work / "deep.toml"
    config.write_text(f"[simulate]\nepisodes = {DEEP}\n")
    return ["simulate", "--config", str(config), "--store", str(work / "s6")]


def _huge_model(work: Path) -> list[str]:
    return ["fit", "--set", "fit.d_model=100000", "--epochs", "1", "--store", str(copy(work, "dmodel"))]


STUDY = '[study]\nname = "NAME"\n\n[[chain]]\nname = "a"\nstages = ["simulate"]\ntask = { name = "lunar-lander", steps = 4 }\n'


def _full_log(work: Path) -> list[str]:
    study = work / "log-study.toml"
    study.write_text(STUDY.replace("NAME", "small"))
    return ["pipeline", "--config", str(study), "--store", str(work / "log-store"), "--log-file", "/dev/full"]


DEEP = "[" * 100_000 + "]" * 100_000
CASES = [
    Case("1 policy.zip planted in a policy and resealed: refused, never unpickled", _policy_zip, 4),
    Case("2 LeRobot README.md a symlink out of the dataset", _symlinked_readme, 3),
    Case("4 a copied model folder with other weights, given by path under the original's id", _foreign_model, 4),
    Case("7 manifest lists an absolute system file", lambda w: _manifest_path(w, "/etc/passwd"), 4),
    Case("7 manifest lists ../../x", lambda w: _manifest_path(w, "../../x"), 4),
    Case("7 latest holds ../../outside/demos/<id>", _latest_escape, 4),
    Case("8 manifest of 100k nested arrays", lambda w: _manifest_body(w, DEEP), 4),
    Case("8 manifest with a 5000-digit integer", lambda w: _manifest_body(w, "9" * 5000), 4),
    Case("8 manifest with 1e999999", lambda w: _manifest_body(w, "1e999999"), 4),
    Case("8 verify lists every problem (two tampered files, one line each)", _two_tampered, 4, lines=2),
    Case("8 pickle in weights.pt, resealed", _pickle_in_weights, 4),
    Case("8 --set nested 50k deep (a longer argument is refused by the OS)",
         lambda w: ["simulate", "--set", f"simulate.episodes={'[' * 50_000}{']' * 50_000}", "--store", str(w / "s1")], 2),
    Case("8 a config file nested 100k deep", _deep_config, 2),
    Case("8 --set with a 4301-digit integer", lambda w: ["simulate", "--set", f"simulate.episodes={'9' * 4301}",
                                                         "--store", str(w / "s2")], 2),
    Case("8 fit.d_model=100000 (more memory than the machine)", _huge_model, 2),
    Case("8 --log-file on a full device", _full_log, 2),
    Case("8 a FIFO given as the log", _fifo, 3),
    Case("8 task.x0_low > task.x0_high", lambda w: ["simulate", "--task", "lunar-lander", "--set", "task.x0_low=[0.6, 0.0]",
                                                    "--store", str(w / "s4")], 2),
    Case("8 a newline in a study name", _study_newline, 2),
    Case("8 a LeRobot dataset over ingest.max_rows", _over_limit, 3),
]
ENV_CASE = Case("8 MIDLE_* variable with a 5000-digit integer", lambda w: ["simulate", "--store", str(w / "s5")], 2)


TIMEOUT_S = 300  # a run still going after this hangs
INTERRUPT_S = 1.0  # how soon an interrupted run must end
MAX_RSS = 1 << 30  # no run may take more memory than this


class Run(NamedTuple):
    """What one command did: exit code, stderr, peak memory, wall and CPU seconds, seconds from SIGINT to its end."""

    code: int
    stderr: str
    rss: int
    wall: float
    cpu: float
    after_interrupt: float | None


def measure(command: list[str], env: dict[str, str], interrupt: float = 0.0) -> Run:
    """Run a command to its end (killed after TIMEOUT_S), with its own peak RSS (wait4) and, with ``interrupt``, a SIGINT."""
    with tempfile.TemporaryFile() as err:
        start = time.monotonic()
        # Ctrl-C's default action in the run, whatever this process inherited (a background job ignores SIGINT)
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=err, env=env,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        sent = None
        while (status := os.wait4(proc.pid, os.WNOHANG))[0] == 0:
            elapsed = time.monotonic() - start
            if interrupt and sent is None and elapsed >= interrupt:
                proc.send_signal(signal.SIGINT)
                sent = time.monotonic()
            elif elapsed > TIMEOUT_S:
                proc.kill()
            time.sleep(0.01)
        end = time.monotonic()
        _, code, usage = status
        proc.returncode = os.waitstatus_to_exitcode(code)
        err.seek(0)
        stderr = err.read().decode("utf-8", errors="replace")
    return Run(proc.returncode, stderr, usage.ru_maxrss * 1024, end - start, usage.ru_utime + usage.ru_stime,
               None if sent is None else end - sent)


def _build_entries(store: Path) -> list[Path]:
    """What a run left in a store's .tmp besides lock files (none where the store path cannot even be looked up)."""
    try:
        return [p for p in (store / ".tmp").glob("*") if not p.name.endswith(".lock")]
    except OSError:
        return []


def _env(case: Case, work: Path, env: dict[str, str] | None) -> dict[str, str]:
    out = {**os.environ, **(env or {})}
    for key, value in (case.env or {}).items():
        value = value.replace("{work}", str(work))
        out[key] = value + os.pathsep + out[key] if key == "PYTHONPATH" and out.get(key) else value
    return out


class Skipped(Exception):
    """A case that cannot run here (no root, no mount rights, no setpriv): reported as skipped with the reason, never as held."""


def _can_run(case: Case) -> None:
    """Raise Skipped when this machine cannot give the case what it needs."""
    if case.root and os.geteuid() != 0:
        raise Skipped("needs root (a tmpfs, a bind mount or dropped capabilities)")
    if case.prefix:
        tried = subprocess.run([*case.prefix, "true"], capture_output=True, text=True) if shutil.which(case.prefix[0]) else None
        if tried is None or tried.returncode:
            why = tried.stderr.strip().splitlines()[0] if tried is not None and tried.stderr.strip() else "not installed"
            raise Skipped(f"cannot run under {case.prefix[0]} here ({why})")


def run_case(case: Case, work: Path, env: dict[str, str] | None = None) -> tuple[str, str]:
    """Run one case; ("held", "FAILED" or "skipped", what happened)."""
    try:
        _can_run(case)
        args = case.make(work)
    except Skipped as why:
        return "skipped", f"not run: {why}"
    done = measure([*case.prefix, MIDLE, *args], _env(case, work, env), case.interrupt)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    stores = [Path(args[i + 1]) for i, a in enumerate(args[:-1]) if a == "--store"]
    leftovers = [p for s in stores for p in _build_entries(s)]
    ran = [m for m in work.rglob("ran")]
    problems = []
    if done.code != case.code:
        problems.append(f"exit {done.code}, expected {case.code}")
    if len(lines) != case.lines or "Traceback" in done.stderr:
        problems.append(f"{len(lines)} stderr lines, expected {case.lines}")
    if case.must not in done.stderr or case.forbid and case.forbid in done.stderr:
        problems.append(f"stderr {'lacks ' + repr(case.must) if case.must not in done.stderr else 'holds ' + repr(case.forbid[:40])}")
    if leftovers or ran:
        problems.append(f"left behind {leftovers + ran}")
    if done.rss > MAX_RSS or done.wall >= TIMEOUT_S or done.after_interrupt is not None and done.after_interrupt > INTERRUPT_S:
        problems.append(f"{done.rss / 2**20:.0f} MB, {done.wall:.1f} s" + (f", {done.after_interrupt:.2f} s after SIGINT" if case.interrupt else ""))
    if case.undo is not None and stores:
        case.undo(stores[0])
        check = measure([MIDLE, "verify", "--store", str(stores[0])], dict(os.environ))
        if check.code != 0:
            problems.append(f"verify afterwards: exit {check.code}: {check.stderr.strip().splitlines()[0][:120] if check.stderr.strip() else ''}")
    cost = f" [{done.rss / 2**20:.0f} MB, {done.cpu:.1f} s CPU, {done.wall:.1f} s" + (
        f", ended {done.after_interrupt:.2f} s after SIGINT]" if done.after_interrupt is not None else "]")
    first = lines[0][:150] if lines else ""
    return ("FAILED", "; ".join(problems) + cost) if problems else ("held", f"exit {done.code}: {first}{cost}")


def main() -> None:
    """Run every case and print one line each; exit 1 if any failed."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/midle-hostile"))
    parser.add_argument("--only", default="", help="run only the cases whose name holds this text (e.g. 32.5)")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(Path(__file__).parent))
    sys.modules.setdefault("hostile_inputs", sys.modules[__name__])  # one module, so the Skipped hostile_store raises is caught here
    from hostile_store import STORE_CASES, unmount_all  # the cases of pointer files, task identity, budgets and the last internal errors

    chosen = [case for case in CASES + STORE_CASES if args.only in case.name]
    try:
        results = [(case, *run_case(case, args.work)) for case in chosen]
    finally:
        unmount_all()
    if args.only in ENV_CASE.name:
        results.append((ENV_CASE, *run_case(ENV_CASE, args.work, env={"MIDLE_SIMULATE__EPISODES": "9" * 5000})))
    for case, status, what in results:
        print(f"{status:7s} {case.name}: {what}")
    counts = {status: sum(s == status for _, s, _ in results) for status in ("held", "FAILED", "skipped")}
    skipped = f", {counts['skipped']} skipped (see each for why)" if counts["skipped"] else ""
    print(f"{counts['held']} of {len(results)} held, {counts['FAILED']} failed{skipped}")
    sys.exit(1 if counts["FAILED"] else 0)


if __name__ == "__main__":
    main()
