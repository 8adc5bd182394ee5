"""The hostile cases of pointer files, task identity, budgets and the last internal errors, for `hostile_inputs.py`.

Each builds its input under the work folder from a copy of a small store, and names what the
run must give: the exit code, one stderr line, text it must (not) echo. Cases that need a small
file system, a read-only mount or dropped capabilities run as root only (``root=True``); a case
with ``undo`` removes what it planted, after which ``midle verify`` on its store must be clean.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import zlib
from pathlib import Path

from hostile_inputs import DEEP, EXAMPLES, Case, Skipped, base_store, copy, latest, midle, reseal

LINEAR_2 = {
    "A": [[1.0, 0.0], [0.0, 1.0]], "B": [[0.4, 0.0], [0.0, 0.4]], "w": [-0.15, 0.0], "Q": [[1.0, 0.0], [0.0, 1.0]],
    "R": [[0.2, 0.0], [0.0, 0.2]], "goals": [[0.65, 0.0], [0.5, 0.15], [0.35, 0.0], [0.5, -0.15]], "demo_centre": [0.5, 0.0],
    "demo_spread": [0.3, 0.3], "start": [0.5, -0.15], "start_spread": [0.02, 0.02], "state_names": ["x", "y"],
    "state_units": ["m", "m"], "command_names": ["vx", "vy"], "command_units": ["m/s", "m/s"], "steps": 6,
}
TEACH = ("--timesteps", "64", "--n-envs", "4", "--set", "teach.n_steps=16", "--set", "teach.batch_size=32")
SECRET = "secret-line-of-a-file-outside-the-store"


def task_file(path: Path, values: dict[str, object]) -> Path:
    """A task file of the linear task holding ``values`` (JSON's arrays and numbers are TOML's)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('name = "linear"\n' + "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items()))
    return path


def task_files(work: Path) -> dict[str, Path]:
    """The 2-state arm, the same with another B, the built-in 3-state arm's form, and states x states tasks of 60 and 300."""
    root = work / "taskfiles"
    out = {"arm2": task_file(root / "arm2.toml", LINEAR_2), "arm3": task_file(root / "arm3.toml", {"steps": 6}),
           "arm2b": task_file(root / "arm2b.toml", {**LINEAR_2, "B": [[0.5, 0.0], [0.0, 0.4]]})}
    for n in (60, 300):
        eye = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
        out[f"s{n}"] = task_file(root / f"s{n}.toml", {
            "A": eye, "B": [[0.4 * v for v in r] for r in eye], "w": [0.0] * n, "Q": eye, "R": [[0.2 * v for v in r] for r in eye],
            "theta": ["B[0,0]"], "theta_low": [0.05], "theta_high": [1.5], "theta_0": [0.7], "goals": [[0.1] * n],
            "demo_centre": [0.0] * n, "demo_spread": [0.3] * n, "start": [0.0] * n, "start_spread": [0.0] * n,
            "state_names": [f"x{i}" for i in range(n)], "state_units": ["m"] * n, "command_names": [f"u{i}" for i in range(n)],
            "command_units": ["m/s"] * n})
    return out


def linear_store(work: Path) -> Path:
    """A store with a model and a policy of the 2-state task file, demos of the 3-state one and of the 2-state one with another B."""
    store, files = work / "linear-base", task_files(work)
    if not (store / "policy" / "latest").is_file():
        shutil.rmtree(store, ignore_errors=True)
        steps = [("simulate", "--task-file", str(files["arm3"]), "--episodes", "3"),
                 ("simulate", "--task-file", str(files["arm2b"]), "--episodes", "3"),
                 ("simulate", "--task-file", str(files["arm2"]), "--episodes", "4"), ("fit", "--epochs", "1"), ("teach", *TEACH)]
        for args in steps:
            done = midle(*args, "--store", str(store))
            if done.returncode:
                raise SystemExit(f"building the linear store failed at {args[0]}: {done.stderr.strip()}")
    return store


def copy_linear(work: Path, name: str) -> tuple[Path, dict[str, str]]:
    """A copy of the linear store and its ids: model, policy, and demos of each task file (demos_arm2, demos_arm2b, demos_arm3)."""
    target = work / name / "store"
    shutil.rmtree(target.parent, ignore_errors=True)
    shutil.copytree(linear_store(work), target)
    ids = {"model": latest(target, "model").name, "policy": latest(target, "policy").name}
    for folder in (target / "demos").iterdir():
        if folder.is_dir():
            label = json.loads((folder / "meta/info.json").read_text())["midle"]["task"]
            ids["demos_" + ("arm3" if len(label["A"]) == 3 else "arm2b" if label["B"][0][0] == 0.5 else "arm2")] = folder.name
    return target, ids


# ---- pointer files ----------------------------------------------------------------------
def _plant(work: Path, name: str, where: str, what: str) -> Path:
    """A store copy whose tag ``x`` (where='tag') or demos/latest (where='latest') is ``what``: zero, fifo, outside, big or longid."""
    store = copy(work, name)
    path = store / "tags" / "x" if where == "tag" else store / "demos" / "latest"
    path.parent.mkdir(exist_ok=True)
    path.unlink(missing_ok=True)
    if what == "zero":
        path.symlink_to("/dev/zero")
    elif what == "fifo":
        os.mkfifo(path)
    elif what == "outside":
        (work / name / "secret.txt").write_text(SECRET + "\n")
        path.symlink_to(work / name / "secret.txt")
    elif what == "big":
        path.write_text("x" * 10_000_000)
    else:
        path.write_text(f"model {'a' * 300}\n")
    return store


def _undo_tag(store: Path) -> None:
    (store / "tags" / "x").unlink(missing_ok=True)


def _undo_latest(store: Path) -> None:
    (store / "demos" / "latest").unlink(missing_ok=True)
    (store / "demos" / "latest").write_text(next(p.name for p in (store / "demos").iterdir() if p.is_dir()) + "\n")


def _pointer(where: str, what: str, command: str) -> Case:
    def make(work: Path) -> list[str]:
        store = _plant(work, f"ptr-{where}-{what}-{command.split()[0]}", where, what)
        return [*command.replace("NAME", "x").split(), "--store", str(store)]

    code = 0 if command == "ls" and where == "tag" else 4  # ls lists the store, skipping a tag it cannot read
    return Case(f"32.1 {where} {what}: midle {command}", make, code, lines=0 if code == 0 else 1,
                forbid=SECRET if what == "outside" else "x" * 100, undo=_undo_tag if where == "tag" else _undo_latest)


# ---- task identity ----------------------------------------------------------------------
def _mismatch(command: str, must: str = "was made for another task") -> Case:
    def make(work: Path) -> list[str]:
        store, ids = copy_linear(work, f"id-{command.split()[0]}-{zlib.crc32(command.encode()) % 10000}")
        files = task_files(work)
        args = command.format(**ids, **{k: str(v) for k, v in files.items()})
        return [*args.split(), "--store", str(store)]

    return Case(f"32.2 {command.split()[0]} of another task file: {command}", make, 3, must=must, undo=lambda s: None)


MISMATCHES = [
    "teach --model {model} --task-file {arm3} --timesteps 64",
    "teach --model {model} --task-file {arm2b} --timesteps 64",
    "simulate --policy {policy} --task-file {arm3} --episodes 2",
    "evaluate --policy {policy} --task-file {arm3} --seeds 1 --episodes 1",
    "evaluate --policy {policy} --task-file {arm2b} --seeds 1 --episodes 1",
    "predict --model {model} --demos {demos_arm3}",
    "fit --demos {demos_arm3} --init-from {model} --epochs 1",
]


# ---- budgets and sizes ------------------------------------------------------------------
def _evaluate_budget(option: str) -> Case:
    return Case(f"32.3 evaluate {option} 1000000000", lambda w: ["evaluate", option, "1000000000", "--store", str(copy(w, "budget" + option))],
                2, must="step rows", undo=lambda s: None)


def _big_task(n: int) -> Case:
    return Case(f"32.4 a task file of {n} states", lambda w: ["simulate", "--task-file", str(task_files(w)[f"s{n}"]), "--store",
                                                             str(copy(w, f"big{n}"))], 2, must=f"n = {n} states", undo=lambda s: None)


def _interrupted(work: Path) -> list[str]:
    """A task of the most states allowed, whose Riccati solves each hold a compiled kernel for 45 ms: Ctrl-C must stop it."""
    from midle_cli.lq.dare import MAX_STATES

    n = MAX_STATES
    values = {**json.loads(json.dumps({k: v for k, v in LINEAR_2.items() if k != "steps"})), "steps": 40}
    A = [[0.99 if i == j else 0.01 if j == i + 1 else 0.0 for j in range(n)] for i in range(n)]  # not diagonal: the doubling kernel
    eye = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    values.update(A=A, B=[[0.4 * v for v in r] for r in eye], w=[0.0] * n, Q=eye, R=[[0.2 * v for v in r] for r in eye],
                  theta=["B[0,0]"], theta_low=[0.05], theta_high=[1.5], theta_0=[0.7], goals=[[0.1] * n], demo_centre=[0.0] * n,
                  demo_spread=[0.3] * n, start=[0.0] * n, start_spread=[0.0] * n, state_names=[f"x{i}" for i in range(n)],
                  state_units=["m"] * n, command_names=[f"u{i}" for i in range(n)], command_units=["m/s"] * n)
    return ["simulate", "--task-file", str(task_file(work / "taskfiles" / f"s{n}.toml", values)), "--episodes", "50",
            "--store", str(copy(work, "sigint"))]


# ---- the last internal errors -----------------------------------------------------------
def _unreadable_kind(work: Path) -> list[str]:
    store = copy(work, "unreadable")
    (store / "model").chmod(0o600)  # listed, not searchable
    return ["verify", "--store", str(store)]


def _undo_unreadable(store: Path) -> None:
    (store / "model").chmod(0o755)


def _jsonl_long_int(work: Path) -> list[str]:
    lines = (EXAMPLES / "jsonl/arm_session.jsonl").read_text().splitlines()
    lines[5] = lines[5].replace('"episode": 0', '"episode": ' + "9" * 5000, 1)
    (work / "jsonl").mkdir(exist_ok=True)
    (work / "jsonl/log.jsonl").write_text("\n".join(lines) + "\n")
    return ["ingest", str(work / "jsonl/log.jsonl"), "--task", "robot-arm", "--mapping", str(EXAMPLES / "jsonl/mapping.toml"),
            "--store", str(copy(work, "jsonl-store"))]


def _task_file_body(body: str) -> Case:
    def make(work: Path) -> list[str]:
        path = work / "taskfiles" / f"body{len(body)}.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"steps = {body}\n")
        return ["simulate", "--task-file", str(path), "--store", str(copy(work, f"tfbody{len(body)}"))]

    return Case(f"32.5 a task file {'nested 100k deep' if body.startswith('[') else 'with a 5000-digit integer'}", make, 2,
                must="nests too deep or holds an integer too long", undo=lambda s: None)


def tiny_study(work: Path) -> Path:
    """A study of one chain that simulates 3 lander episodes of 4 steps."""
    study = work / "tiny-study.toml"
    study.write_text('[study]\nname = "tiny"\n\n[[chain]]\nname = "a"\nstages = ["simulate"]\ntask = { name = "lunar-lander", steps = 4 }\n'
                     "[chain.simulate]\nepisodes = 3\n")
    return study


def _no_dask(work: Path) -> list[str]:
    """A pipeline on the dask backend where ``import distributed`` fails (a stand-in package first on the path)."""
    fake = work / "no-dask"
    (fake / "distributed").mkdir(parents=True, exist_ok=True)
    (fake / "distributed/__init__.py").write_text('raise ImportError("the dask extra is not installed")\n')
    return ["pipeline", "--config", str(tiny_study(work)), "--backend", "dask", "--store", str(copy(work, "nodask"))]


MOUNTS: list[Path] = []
"""What the cases mounted, for ``unmount_all`` once every case has run."""


def unmount_all() -> None:
    """Unmount every tmpfs and bind mount the cases made."""
    while MOUNTS:
        subprocess.run(["umount", str(MOUNTS.pop())], capture_output=True)


def _mounted(work: Path, name: str, options: str) -> Path:
    """A copy of the base store on a 5 MB tmpfs filled to the last byte ('full'), or on a read-only bind mount ('ro')."""
    root = work / name
    mount = root / "mnt"
    subprocess.run(["umount", str(mount)], capture_output=True)
    shutil.rmtree(root, ignore_errors=True)
    mount.mkdir(parents=True)
    MOUNTS.append(mount)
    if options == "full":
        _mount(["-t", "tmpfs", "-o", "size=5m", "tmpfs", str(mount)])
        shutil.copytree(base_store(work), mount / "store")
        with open(mount / "filler", "wb") as fh:
            try:
                while True:
                    fh.write(b"\0" * 65536)
                    fh.flush()
            except OSError:
                pass
        return mount / "store"
    shutil.copytree(base_store(work), root / "store")
    _mount(["--bind", str(root / "store"), str(mount)])
    _mount(["-o", "remount,bind,ro", str(mount)])
    return mount


def _mount(args: list[str]) -> None:
    """Run mount with ``args``; a Skipped naming mount's complaint where this machine does not let it (no CAP_SYS_ADMIN)."""
    done = subprocess.run(["mount", *args], capture_output=True, text=True)
    if done.returncode:
        raise Skipped(f"cannot mount here: {(done.stderr.strip() or f'mount exited {done.returncode}').splitlines()[0]}")


def _unmount(store: Path) -> None:
    """Free the full disk, or unmount the read-only store (its copy beneath stays for verify)."""
    if (store.parent / "filler").exists():
        (store.parent / "filler").unlink()
    elif store.name == "mnt":
        subprocess.run(["umount", str(store)], capture_output=True)


def _full(command: str) -> Case:
    """pipeline stops at its first write (exit 4, "free space"); gc, which frees space, runs (exit 0)."""
    def make(work: Path) -> list[str]:
        store = _mounted(work, "full-" + command, "full")
        return [command, *(["--config", str(tiny_study(work))] if command == "pipeline" else []), "--store", str(store)]

    code = 4 if command == "pipeline" else 0
    return Case(f"32.5 {command} on a full disk", make, code, lines=1 if code else 0, must="free space" if code else "", root=True,
                undo=_unmount)


def _no_write_permission(work: Path) -> list[str]:
    """A store folder its user may read but not write (run with the capabilities that override permissions dropped)."""
    store = copy(work, "nowrite")
    for folder in (store, store / ".tmp"):
        folder.chmod(0o555)
    return ["pipeline", "--config", str(tiny_study(work)), "--store", str(store)]


def _undo_no_write(store: Path) -> None:
    for folder in (store, store / ".tmp"):
        folder.chmod(0o755)


def _read_only_gc(work: Path) -> list[str]:
    return ["gc", "--dry-run", "--store", str(_mounted(work, "ro", "ro"))]


def _foreign_tag(work: Path) -> list[str]:
    store, other = copy(work, "foreign-tag"), work / "foreign-tag" / "other"
    folder = latest(store, "model")
    shutil.copytree(folder, other / folder.name)
    shutil.rmtree(folder)
    (store / "model" / "latest").unlink()
    return ["tag", "best", str(other / folder.name), "--store", str(store)]


def _undo_foreign(store: Path) -> None:
    other = store.parent / "other"
    for folder in other.iterdir():
        shutil.copytree(folder, store / "model" / folder.name)
        (store / "model" / "latest").write_text(folder.name + "\n")


def _policy_os_system(work: Path) -> list[str]:
    """policy.pt re-saved with a pickle of os.system in its data.pkl, and resealed."""
    import zipfile

    store = copy(work, "ossystem")
    folder = latest(store, "policy")
    pt = folder / "policy.pt"
    with zipfile.ZipFile(pt) as src:
        entries = {i.filename: src.read(i.filename) for i in src.infolist()}
    name = next(n for n in entries if n.endswith("data.pkl"))
    entries[name] = b"\x80\x02cposix\nsystem\nq\x00X\x04\x00\x00\x00trueq\x01\x85q\x02Rq\x03."
    with zipfile.ZipFile(pt, "w") as dst:
        for entry, data in entries.items():
            dst.writestr(entry, data)
    reseal(folder, "policy.pt")
    return ["verify", "--store", str(store)]


def _dangling_tag(work: Path) -> list[str]:
    store = copy(work, "dangling")
    (store / "tags").mkdir(exist_ok=True)
    (store / "tags" / "gone").write_text(f"model {'0' * 16}\n")
    return ["gc", "--dry-run", "--store", str(store)]


def _undo_dangling(store: Path) -> None:
    (store / "tags" / "gone").unlink(missing_ok=True)


def _fifo_in_folder(work: Path) -> list[str]:
    folder = work / "fifo-folder"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    shutil.copy(EXAMPLES / "csv/arm_study.csv", folder / "arm_study.csv")
    os.mkfifo(folder / "more.csv")
    return ["ingest", str(folder), "--task", "robot-arm", "--mapping", str(EXAMPLES / "csv/mapping.toml"), "--store", str(copy(work, "fifofold"))]


def _store_of(work: Path, name: str) -> list[str]:
    return ["--store", str(copy(work, name))]


STORE_CASES = [
    *[_pointer(where, what, command) for where, what, command in [
        ("tag", "zero", "show NAME"), ("tag", "zero", "fit --demos NAME --epochs 1"), ("latest", "zero", "show latest --kind demos"),
        ("latest", "zero", "fit --epochs 1"), ("tag", "fifo", "show NAME"), ("tag", "fifo", "fit --demos NAME --epochs 1"),
        ("tag", "fifo", "ls"), ("latest", "fifo", "ls"), ("tag", "outside", "show NAME"), ("tag", "big", "show NAME"),
        ("tag", "longid", "verify")]],
    *[_mismatch(c) for c in MISMATCHES], _mismatch("fit --demos {demos_arm2} --demos {demos_arm2b} --epochs 1", "cannot be pooled"),
    _evaluate_budget("--seeds"), _evaluate_budget("--episodes"), _big_task(60), _big_task(300),
    Case("32.4 Ctrl-C 20 s into a simulate of the most states allowed (in the Riccati kernels)", _interrupted, 130, interrupt=20.0,
         undo=lambda s: None),
    Case("32.5 verify with a kind folder that can be listed but not searched", _unreadable_kind, 4, lines=3, root=True,
         undo=_undo_unreadable, prefix=("setpriv", "--bounding-set", "-dac_override,-dac_read_search")),
    Case("32.5 a JSONL row with a 5000-digit integer: quarantined", _jsonl_long_int, 0, lines=0, undo=lambda s: None),
    _task_file_body(DEEP), _task_file_body("9" * 5000),
    Case("32.5 a 300-character artifact reference", lambda w: ["show", "g" * 300, *_store_of(w, "longref")], 4, must="no artifact matches",
         undo=lambda s: None),
    Case("32.5 a store path with a 300-character name", lambda w: ["ls", "--store", str(w / ("g" * 300))], 2, must="cannot be looked up"),
    Case("32.5 pipeline --backend dask without the dask extra", _no_dask, 2, must="needs the dask extra",
         env={"PYTHONPATH": "{work}/no-dask"}, undo=lambda s: None),
    _full("pipeline"), _full("gc"),
    Case("32.5 gc --dry-run on a read-only store", _read_only_gc, 0, lines=0, root=True, undo=_unmount),
    Case("32.5 pipeline on a store its user may not write", _no_write_permission, 4, must="make this one writable", root=True,
         undo=_undo_no_write, prefix=("setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--inh-caps=-all")),
    Case("32.6 midle tag of a model folder from another store", _foreign_tag, 4, must="does not hold", undo=_undo_foreign),
    Case("32.6 a --set value with newlines", lambda w: ["simulate", "--set", "simulate.robot=a\nb\nc", *_store_of(w, "newline")], 2,
         must="a\\nb\\nc", undo=lambda s: None),
    Case("32.6 --policy and --task-file name no --task", lambda w: ["simulate", "--policy", latest(copy(w, "taskname"), "policy").name,
                                                                    "--task-file", str(task_files(w)["arm2"]), "--store",
                                                                    str(w / "taskname" / "store")], 3, forbid="--task lunar-lander and",
         undo=lambda s: None),
    Case("32.6 verify of a resealed policy.pt whose data.pkl calls os.system", _policy_os_system, 4),
    Case("32.7 MIDLE_SIMULATE_EPISODES (one underscore)", lambda w: ["simulate", *_store_of(w, "oneunderscore")], 2,
         env={"MIDLE_SIMULATE_EPISODES": "3"}, must="MIDLE_SIMULATE__EPISODES", undo=lambda s: None),
    Case("32.7 gc with a dangling tag says so", _dangling_tag, 0, must="keeps nothing", undo=_undo_dangling),
    Case("32.7 a FIFO inside an ingest folder", _fifo_in_folder, 3, must="not a regular file", undo=lambda s: None),
    Case("32.7 a negative demo_spread", lambda w: ["simulate", "--task", "robot-arm", "--set", "task.demo_spread=-0.3",
                                                   *_store_of(w, "spread")], 2, must="half-width", undo=lambda s: None),
]
