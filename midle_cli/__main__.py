"""`python -m midle_cli` runs the command line."""

from midle_cli.cli import main

main()
