"""The artifact store and the file formats of each artifact kind."""

from midle_cli.artifacts.store import KINDS, Artifact, Store

__all__ = ["KINDS", "Artifact", "Store"]
