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

    def as_flag(self, flag_names: dict[str, str] | None = None) -> str:
        """The message with the field spelled as its command-line flag (``flag_names``
        maps fields whose flag is spelled differently)."""
        name = (flag_names or {}).get(self.field, self.field).replace("_", "-")
        return f"--{name}={self.value!r}: {self.allowed}"


class RunFolderError(ValueError):
    """A run folder, metrics file or checkpoint that is missing, corrupt or incompatible."""


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM arrived; the run stopped after its current chunk.

    Attributes: signum, step (env steps done), checkpoint (the file written, or None when
    the run has no folder).
    """

    def __init__(self, signum: int, step: int, checkpoint):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(f"interrupted by signal {signum} at step {step}")


class TrainingDiverged(Exception):
    """A NaN or infinity in the loss, the Q-values or the parameters.

    Attributes: step, quantity, seed, checkpoint (the last good checkpoint, or None).
    """

    def __init__(self, step: int, quantity: str, seed: int, checkpoint):
        self.step, self.quantity, self.seed, self.checkpoint = step, quantity, seed, checkpoint
        kept = f"the last good checkpoint is {checkpoint}" if checkpoint else \
            "no checkpoint had been written yet"
        super().__init__(f"training diverged at step {step}: {quantity} became NaN or "
                         f"infinite (seed {seed}); {kept}")
