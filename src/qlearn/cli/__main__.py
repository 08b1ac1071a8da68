"""``python -m qlearn.cli ...``: the same as the ``qlearn`` console script."""

from qlearn.cli import console

console()
