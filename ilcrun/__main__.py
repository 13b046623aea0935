"""`python -m ilcrun ...` runs the CLI (through :mod:`ilcrun._entry`: an interrupt during the imports is one line)."""

from ilcrun._entry import main

main()
