"""`python -m ilcrun ...` runs the CLI."""

from .cli import main_process

main_process()
