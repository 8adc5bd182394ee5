"""f_phi, the learned dynamics of human learning, and its maximum-likelihood fit."""

from midle_cli.model.ensemble import ModelEnsemble, fit_members, spread
from midle_cli.model.rule import ARCHS, GradientRuleModel, LearnedRuleModel, build_model, goal_relative_predictor
from midle_cli.model.sequences import Sequences, pad_episodes
from midle_cli.model.train import EpochRecord, Scores, TrainConfig, episode_theta_errors, evaluate, score, set_feature_scale, train
from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig

FPhi = LearningDynamicsModel | ModelEnsemble
"""f_phi as fitted: one model, or an ensemble answering as its members' mean."""

__all__ = [
    "ARCHS", "EpochRecord", "FPhi", "GradientRuleModel", "KVCache",
    "LearnedRuleModel", "LearningDynamicsModel", "ModelConfig", "ModelEnsemble", "Scores",
    "Sequences", "TrainConfig",
    "build_model", "episode_theta_errors", "evaluate", "fit_members", "goal_relative_predictor",
    "pad_episodes", "score", "set_feature_scale", "spread", "train",
]
