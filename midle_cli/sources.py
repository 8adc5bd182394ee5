"""The words that say where a default constant comes from, shared by the settings' tables and the learner zoo's records."""

from __future__ import annotations

PAPER = "paper"
LATER = "authors' later code"
OURS = "our choice"
SOURCES = (PAPER, LATER, OURS)
