"""Option help that states each setting's default from where it is defined: the settings' dataclasses.

A stage command's option help ends in ``[default: {fit.epochs}]``; the placeholder is filled from the
field's default when the help is shown, so a default is written once, on its field (config.py), and
the dataclasses, with what they import, load only for ``--help``.
"""

from __future__ import annotations

import re
from typing import Any

from typer.core import TyperCommand

PLACEHOLDER = re.compile(r"\{([a-z_]+(?:\.[a-z_]+)+)\}")
"""``{section.field}`` or ``{section.table.field}`` in a help string."""


def fill(help_text: str) -> str:
    """A help string with every ``{section.field}`` replaced by that setting's default."""
    from midle_cli.config import default_text

    return PLACEHOLDER.sub(lambda m: default_text(m.group(1)), help_text)


class SettingsHelp(TyperCommand):
    """A command whose option help names settings' defaults as placeholders, filled when the help is shown."""

    def format_help(self, ctx: Any, formatter: Any) -> None:
        """Fill the placeholders, then format as usual."""
        for param in self.params:
            text = getattr(param, "help", None)
            if isinstance(text, str) and "{" in text:
                param.help = fill(text)  # type: ignore[attr-defined]
        super().format_help(ctx, formatter)
