"""f_phi, the learned dynamics of human learning: its forms (model/forms/), their maximum-likelihood fit, ensembles, the robot's command filter."""

from midle_cli.model.ensemble import ModelEnsemble, fit_members, spread
from midle_cli.model.forms import FORMS, Form, RecurrentForm, build_model, chooses, fit_form, form_of
from midle_cli.model.fphi import FPhi, FPhiBase, ModelConfig
from midle_cli.model.sequences import Sequences, pad_episodes
from midle_cli.model.train import SHARED, START_FORMS, EpochRecord, Scores, TrainConfig, episode_theta_errors, evaluate, score, train

__all__ = [
    "FORMS", "SHARED", "START_FORMS", "EpochRecord", "FPhi", "FPhiBase", "Form", "ModelConfig", "ModelEnsemble",
    "RecurrentForm", "Scores", "Sequences", "TrainConfig", "build_model", "chooses", "episode_theta_errors", "evaluate",
    "fit_form", "fit_members", "form_of", "pad_episodes", "score", "spread", "train",
]
