"""midle: model and influence the dynamics of human learning, from the command line."""

__version__ = "0.1.0"
