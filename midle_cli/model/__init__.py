"""f_phi, the learned dynamics of human learning, and its maximum-likelihood fit."""

from midle_cli.model.sequences import Sequences, pad_episodes
from midle_cli.model.train import EpochRecord, Scores, TrainConfig, episode_theta_errors, evaluate, score, set_feature_scale, train
from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig

__all__ = [
    "EpochRecord", "KVCache", "LearningDynamicsModel", "ModelConfig", "Scores", "Sequences", "TrainConfig",
    "episode_theta_errors", "evaluate", "pad_episodes", "score", "set_feature_scale", "train",
]
