"""Model-predictive robots: receding-horizon planning through the robot's model of the human's learning."""

from midle_cli.planning.mpc import METHODS, Planner, PlannerSettings, PlanningRobot

__all__ = ["METHODS", "Planner", "PlannerSettings", "PlanningRobot"]
