"""Load datasets with LeRobot's own LeRobotDataset and print what it read, as JSON (run by the lerobot environment's python).

Run as ``python tests/lerobot_load.py FOLDER...`` by tests/test_lerobot_roundtrip.py in the environment `make lerobot-env`
builds; it imports lerobot, never midle. PyPI has no CPU build of torchvision for this project's torch 2.13 (its CUDA wheel
cannot load its operators there), so torchvision is a placeholder module here: LeRobotDataset imports it at the top of its
modules for image transforms and video decoding, and the datasets checked hold neither images nor videos, so no call reaches
it (one that did would raise).
"""

from __future__ import annotations

import importlib.machinery
import json
import sys
import types


def _placeholder_torchvision() -> None:
    class Unavailable:
        def __init__(self, *args: object, **kwargs: object) -> None:
            raise RuntimeError("torchvision is not installed in this interpreter: the datasets checked hold no images or videos")

    modules = {name: types.ModuleType(name) for name in ("torchvision", "torchvision.transforms", "torchvision.transforms.v2",
                                                          "torchvision.io")}
    modules["torchvision.transforms"].ToTensor = Unavailable  # type: ignore[attr-defined]
    for name in ("Transform", "Compose", "ColorJitter", "RandomAffine", "RandomResizedCrop", "SharpnessJitter"):
        setattr(modules["torchvision.transforms.v2"], name, Unavailable)
    modules["torchvision.io"].VideoReader = Unavailable  # type: ignore[attr-defined]
    modules["torchvision"].transforms = modules["torchvision.transforms"]  # type: ignore[attr-defined]
    modules["torchvision"].io = modules["torchvision.io"]  # type: ignore[attr-defined]
    modules["torchvision.transforms"].v2 = modules["torchvision.transforms.v2"]  # type: ignore[attr-defined]
    for name, module in modules.items():
        module.__spec__ = importlib.machinery.ModuleSpec(name, None)
        sys.modules[name] = module


def main(folders: list[str]) -> None:
    _placeholder_torchvision()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for folder in folders:
        try:
            ds = LeRobotDataset("midle/demos", root=folder)
            first, last = ds[0], ds[len(ds) - 1]
            shapes = {k: list(v.shape) for k, v in first.items() if hasattr(v, "shape")}
            values = {k: v.tolist() for k, v in first.items() if hasattr(v, "tolist")}
            out = {"folder": folder, "ok": True, "frames": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "shapes": shapes,
                   "first": values, "last_episode": int(last["episode_index"]), "task": first.get("task"),
                   "robot_type": ds.meta.robot_type, "names": {k: f.get("names") for k, f in ds.meta.features.items()}}
        except Exception as exc:  # noqa: BLE001 - every failure is reported to the test, which says which dataset and why
            out = {"folder": folder, "ok": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
