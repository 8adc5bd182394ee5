"""The whole pipeline from one command: study files, chains of stages fed by id, one pipeline per store at a time."""

from midle_cli.pipeline.runner import DEFAULT_STUDY, Backend, PipelineResult, StageFailed, run, store_path
from midle_cli.pipeline.study import Chain, Study, load

__all__ = ["DEFAULT_STUDY", "Backend", "Chain", "PipelineResult", "StageFailed", "Study", "load", "run", "store_path"]
