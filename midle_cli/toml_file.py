"""TOML files of settings, studies, mappings and task files, read with one set of guards."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import tomllib

from midle_cli.errors import UsageError


def load_toml(path: Path, what: str, missing_fix: str) -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is a UsageError naming it."""
    if path.exists() and not path.is_file() and not path.is_dir():  # opening a FIFO would wait for a writer forever
        raise UsageError(f"{what} {path} is not a regular file (a FIFO, socket or device); fix: give a TOML file")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UsageError(f"{what} {path} does not exist; fix: {missing_fix}") from None
    except IsADirectoryError:
        raise UsageError(f"{what} {path} is a directory; fix: give a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{what} {path} is not valid TOML ({exc}); fix: check its syntax") from None
    except (RecursionError, ValueError):  # tables or arrays nested thousands deep, an integer of over 4300 digits
        raise UsageError(f"{what} {path} nests too deep or holds an integer too long to read (over 4300 digits); "
                         "fix: check its values") from None
    except OSError as exc:
        raise UsageError(f"{what} {path} cannot be read ({exc.strerror or exc}); fix: make it readable") from None
