"""The policy artifact's ``policy.zip``, written so that the same training gives the same bytes.

SB3's zip holds facts of the process beside the network: the training's start time, each recent
episode's elapsed seconds, the time each entry was written, the host's kernel, and in its
readable copy of the policy class the memory address of every method. Ids hash their inputs'
content, so those would give every evaluation of a retrained policy a new id, and a policy trained
in another process or on another host another one. They are zeroed here; the tensors, the settings
and the library versions stay as SB3 wrote them.
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path
from typing import Any

EPOCH = (1980, 1, 1, 0, 0, 0)
SYSTEM_INFO = "system_info.txt"
DATA = "data"
ADDRESS = re.compile(rb" at 0x[0-9a-f]+")


def save(ppo: Any, path: Path) -> None:
    """Save a trained SB3 model to ``path`` without its clock readings or its host's name."""
    ppo.start_time = 0
    for info in ppo.ep_info_buffer or []:
        info["t"] = 0.0
    ppo.save(path)
    _normalise(path)


def _normalise(path: Path) -> None:
    """Rewrite the zip with every entry dated 1980-01-01, no memory addresses and no OS line in its system info."""
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w") as dst:
        for entry in src.infolist():
            data = src.read(entry.filename)
            if entry.filename == SYSTEM_INFO:
                data = b"".join(line for line in data.splitlines(keepends=True) if not line.startswith(b"- OS:"))
            elif entry.filename == DATA:
                data = ADDRESS.sub(b" at 0x0", data)  # inside JSON strings: the file stays valid JSON
            dst.writestr(zipfile.ZipInfo(entry.filename, date_time=EPOCH), data, compress_type=entry.compress_type)
    os.replace(tmp, path)
