"""`python -m ilcrun ...` runs the CLI."""

from ilcrun.cli import main_process

main_process()
