"""The one error type for bad user input."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value outside what is allowed.

    ``str(error)`` is one line naming the field, the value and what is allowed; the CLI
    prints it with the field written as its flag and exits with status 2.
    """

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={value!r}: {allowed}")

    def as_flag(self) -> str:
        """The same message with the field spelled as a command-line flag."""
        return f"--{self.field.replace('_', '-')}={self.value!r}: {self.allowed}"


class RunFolderError(ValueError):
    """A run folder, metrics file or checkpoint that is missing, corrupt or incompatible."""
