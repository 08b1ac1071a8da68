"""``python -m qlearn ...``: the same as the ``qlearn`` command."""

from qlearn.cli import console

console()
