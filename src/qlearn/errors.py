"""The error types for bad user input, and the check helpers every config uses.

``ConfigError`` (a bad value: the CLI prints it as ``--flag=value: allowed``) and
``UserError`` (a folder, file or resource the user named: printed as is) are one line and
exit status 2; ``RunWriteError`` (the run folder could not be written once training had
begun) and ``TrainingDiverged`` exit 1. ``QlearnWarning`` is a run that will go but
cannot learn, printed by the CLI as one line.
"""

from __future__ import annotations

import math

# The largest count a compiled program holds: step counters and periods are int32.
INT32_MAX = 2**31 - 1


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


class UserError(ValueError):
    """A one-line error about something the user named (a folder, a file, the machine's
    memory); the CLI prints ``qlearn: error: <message>`` and exits with status 2."""


class RunFolderError(UserError):
    """A run folder, metrics file or checkpoint that is missing, corrupt or incompatible,
    or in use by another process."""


class CorruptFileError(RunFolderError):
    """A checkpoint or parameter file that fails its checksum or does not parse (a
    resumed run falls back to an older checkpoint)."""


class ResourceError(UserError):
    """A run that needs more than this machine has (memory), refused before allocating."""


class RunWriteError(Exception):
    """The run folder could not be written once training had begun (a full or read-only
    disk): one line naming the file and the reason; the CLI exits with status 1. The
    checkpoints already written stay intact."""


class QlearnWarning(UserWarning):
    """A run that goes but cannot learn as configured (the CLI prints it as one line)."""


def os_error_message(error: OSError) -> str:
    """An OSError as one line: the path(s) it names and the reason."""
    reason = error.strerror or str(error)
    names = [str(n) for n in (error.filename, getattr(error, "filename2", None)) if n]
    return f"{' -> '.join(names)}: {reason}" if names else reason


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM arrived; the run stopped after its current chunk.

    Attributes: signum, step (env steps done), checkpoint (the file written, or None when
    the run has no folder).
    """

    def __init__(self, signum: int, step: int, checkpoint):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(f"interrupted by signal {signum} at step {step}")


class StopTraining(Exception):
    """Raised by a run's ``on_chunk`` callback to end the run early and cleanly: a
    checkpoint and the final files are written as at the planned end (returning False
    does the same). Its message, if any, is recorded as the reason."""


class TrainingDiverged(Exception):
    """A NaN or infinity in the loss, the Q-values or the parameters.

    The message says what to change: resuming replays the same computation and diverges
    again, so it suggests a new run with a lower learning rate or stronger gradient
    clipping, naming the run's values when ``settings`` gives them.

    Attributes: step, quantity, seed, checkpoint (the last good checkpoint, or None),
    settings (field -> value of the run's learning_rate and max_grad_norm, where known).
    """

    def __init__(self, step: int, quantity: str, seed: int, checkpoint,
                 settings: dict | None = None):
        self.step, self.quantity, self.seed, self.checkpoint = step, quantity, seed, checkpoint
        self.settings = dict(settings or {})
        kept = f"the last good checkpoint is {checkpoint}" if checkpoint else \
            "no checkpoint had been written yet"

        def now(field):
            if field not in self.settings:
                return ""
            value = self.settings[field]
            return f", now {value:g}" if is_number(value) else f", now {value}"

        super().__init__(f"training diverged at step {step}: {quantity} became NaN or "
                         f"infinite (seed {seed}); resuming would diverge again the same "
                         f"way: train a new run with a lower learning rate (--learning-rate"
                         f"{now('learning_rate')}) or stronger gradient clipping (a smaller "
                         f"--max-grad-norm{now('max_grad_norm')}); {kept}")

    def with_settings(self, settings: dict) -> "TrainingDiverged":
        """The same divergence, its message naming the run's ``settings``."""
        return TrainingDiverged(self.step, self.quantity, self.seed, self.checkpoint,
                                settings)


# ----- the check helpers every config's ``validate`` uses ----------------------------------

def require(ok: bool, field: str, value, allowed: str) -> None:
    """Raise ConfigError(field, value, allowed) unless ``ok``."""
    if not ok:
        raise ConfigError(field, value, allowed)


def is_int(value) -> bool:
    """An integer (Python or NumPy), not a bool."""
    import numpy as np

    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value) -> bool:
    """A real number (int or float, Python or NumPy), not a bool and not NaN."""
    import numpy as np

    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)) and not math.isnan(value))


def check_ints(config, names, lowest: int = 1, highest: int = INT32_MAX) -> None:
    """Each named field of ``config`` is an integer in [``lowest``, ``highest``] (by
    default at most what the compiled program's int32 counters hold)."""
    for name in names:
        value = getattr(config, name)
        require(is_int(value) and value >= lowest, name, value,
                f"must be an integer >= {lowest}")
        require(value <= highest, name, value, f"must be an integer <= {highest} "
                f"(what the compiled program's int32 holds)" if highest == INT32_MAX
                else f"must be an integer <= {highest}")


def check_bools(config, names) -> None:
    """Each named field of ``config`` is true or false."""
    for name in names:
        value = getattr(config, name)
        require(isinstance(value, bool), name, value, "must be true or false")


def check_unit_interval(config, names) -> None:
    """Each named field of ``config`` is a number in [0, 1]."""
    for name in names:
        value = getattr(config, name)
        require(is_number(value) and 0.0 <= value <= 1.0, name, value, "must be in [0, 1]")


def check_positive(config, names) -> None:
    """Each named field of ``config`` is a finite number > 0."""
    for name in names:
        value = getattr(config, name)
        require(is_number(value) and 0 < value < math.inf, name, value,
                "must be a finite number > 0")


def check_choices(config, choices: dict) -> None:
    """Each field named in ``choices`` (name -> allowed names) holds one of them."""
    for name, allowed in choices.items():
        value = getattr(config, name)
        require(isinstance(value, str) and value in allowed, name, value,
                f"allowed: {', '.join(allowed)}")
