"""Model-predictive robots: receding-horizon planning through the human's learning dynamics."""

from midle_cli.planning.mpc import (
    METHODS,
    FittedLearning,
    Planner,
    PlannerSettings,
    PlanningRobot,
    StaticLearning,
    TrueLearning,
    mean_command,
)

__all__ = ["METHODS", "FittedLearning", "Planner", "PlannerSettings", "PlanningRobot", "StaticLearning", "TrueLearning", "mean_command"]
