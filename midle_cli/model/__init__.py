"""f_phi, the learned dynamics of human learning, and its maximum-likelihood fit."""

from midle_cli.model.ensemble import ModelEnsemble, fit_members, spread
from midle_cli.model.rule import (
    ARCHS,
    GRADIENT_ARCHS,
    RECURRENT_ARCHS,
    BayesStepModel,
    GradientRuleModel,
    GradientStepModel,
    LearnedRuleModel,
    build_model,
    goal_relative_predictor,
)
from midle_cli.model.sequences import Sequences, pad_episodes
from midle_cli.model.train import START_FORMS, EpochRecord, Scores, TrainConfig, episode_theta_errors, evaluate, score, set_feature_scale, train
from midle_cli.model.transformer import KVCache, LearningDynamicsModel, ModelConfig

FPhi = LearningDynamicsModel | ModelEnsemble
"""f_phi as fitted: one model, or an ensemble answering as its members' mean."""

__all__ = [
    "ARCHS", "GRADIENT_ARCHS", "RECURRENT_ARCHS", "BayesStepModel", "EpochRecord", "FPhi", "GradientRuleModel", "GradientStepModel", "KVCache",
    "LearnedRuleModel", "LearningDynamicsModel", "ModelConfig", "ModelEnsemble", "Scores",
    "START_FORMS", "Sequences", "TrainConfig",
    "build_model", "episode_theta_errors", "evaluate", "fit_members", "goal_relative_predictor",
    "pad_episodes", "score", "set_feature_scale", "spread", "train",
]
