"""`python -m ilcrun ...` runs the CLI."""

from .cli import app

app(prog_name="ilcrun")
