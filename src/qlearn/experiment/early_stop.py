"""Ending a run early, on purpose: a return reached, or the caller's say-so.

``StopRule(at_return=R, patience=K)`` ends a run once K evaluations in a row average at
least R (the mean over seeds of each evaluation's greedy mean return). A run's
``on_chunk`` callback ends it by returning False or raising ``qlearn.StopTraining``.
Either way the driver writes a checkpoint and the final files, as at the planned end, and
the run folder's ``stopped.json`` says at which step and why; a rule is recorded in
config.json (``"stop"``), so a resumed run keeps it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from qlearn.errors import ConfigError, StopTraining, is_int, is_number

STOPPED = "stopped.json"


@dataclasses.dataclass(frozen=True)
class StopRule:
    """End a run once ``patience`` evaluations in a row average at least ``at_return``.

    Attributes:
      at_return: the greedy mean return to reach (mean over seeds of an evaluation).
      patience: consecutive evaluations that must reach it (>= 1).
    """

    at_return: float
    patience: int = 1

    def validate(self) -> None:
        if not is_number(self.at_return) or not math.isfinite(self.at_return):
            raise ConfigError("stop_at_return", self.at_return, "must be a finite number")
        if not is_int(self.patience) or self.patience < 1:
            raise ConfigError("stop_patience", self.patience, "must be an integer >= 1")


def rule_from_config(config: dict) -> StopRule | None:
    """The StopRule a config.json records, or None."""
    entry = config.get("stop")
    return None if entry is None else StopRule(**entry)


class Watch:
    """Decides, after each evaluation, whether the run ends early; ``reason`` says why."""

    def __init__(self, rule: StopRule | None, on_chunk=None, rows: list[dict] = ()):
        """``rows``: the metrics rows a resumed run already has (their evaluations count
        toward the rule's streak, as if the run had never stopped)."""
        self.rule, self.on_chunk, self.streak, self.reason = rule, on_chunk, 0, None
        by_step: dict[int, list[dict]] = {}
        for row in rows:
            by_step.setdefault(int(row["step"]), []).append(row)
        for step in sorted(by_step):
            self._count(by_step[step])
        self.reason = None  # a rule met before the checkpoint had already ended the run

    def evaluated(self, rows: list[dict]) -> None:
        """The rows of one evaluation (one per seed): the caller's callback, then the rule."""
        if self.on_chunk is not None:
            try:
                if self.on_chunk(rows) is False:
                    self.reason = "on_chunk returned False"
            except StopTraining as stop:
                self.reason = str(stop) or "on_chunk raised StopTraining"
        if self.reason is None:
            self._count(rows)

    def _count(self, rows: list[dict]) -> None:
        if self.rule is None:
            return
        mean = sum(r["eval_return_mean"] for r in rows) / len(rows)
        self.streak = self.streak + 1 if mean >= self.rule.at_return else 0
        if self.streak >= self.rule.patience:
            self.reason = (f"{self.rule.patience} evaluation(s) in a row averaged >= "
                           f"{self.rule.at_return:g}")


class EndedEarly(Exception):
    """Raised inside a run's chunk callback once ``Watch`` has a reason: the run ends at
    ``step`` (its checkpoint written) with ``state``."""

    def __init__(self, state, step: int):
        super().__init__(step)
        self.state, self.step = state, step


def write_stopped(run_dir: Path, step: int, reason: str) -> None:
    from qlearn.experiment.run_folder import write_atomic

    write_atomic(Path(run_dir) / STOPPED,
                 (json.dumps({"step": step, "reason": reason}) + "\n").encode())


def read_stopped(run_dir: Path) -> dict | None:
    """{"step", "reason"} of a run folder that stopped early, or None."""
    try:
        return json.loads((Path(run_dir) / STOPPED).read_text())
    except (OSError, ValueError):
        return None
