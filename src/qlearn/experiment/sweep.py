"""Sweep specs: parsing and validation, trial expansion and the sweep folder.

A spec (YAML or JSON) names a base configuration, a search space and how to search it::

    env: CartPole-v1          # the environment of every trial
    algo: dqn                 # dqn (default), pqn or qt_opt
    seeds: 2                  # seeds per trial, vmapped in one program
    search: grid              # grid (the cartesian product), random or optuna
    num_trials: 8             # random and optuna: how many configurations to try
    seed: 0                   # random and optuna: the seed of the draws (TPE's)
    pruner: median            # optuna only: median (default), hyperband or none
    objective: final_return   # optuna only: final_return (default) or auc_return
    direction: maximize       # optuna only: maximize (default) or minimize
    base:                     # fixed values of any agent or TrainConfig field
      total_steps: 4000
    space:                    # field -> list of values, or (random) a range
      learning_rate: [0.01, 0.003]
      target_update_period: [200, 400]
      # random search: tau: {low: 0.01, high: 1.0, log: true}
    resources: {num_cpus: 1, num_gpus: 0}   # per trial, on Ray
    max_retries: 3                          # Ray: retries of a failed or killed trial
    backend: vmap         # local (default), ray, or vmap (trials x seeds in one program)

A grid is the cartesian product of the lists, in the order written (the last field
varies fastest). A random search draws ``num_trials`` configurations with
``numpy.random.default_rng(seed)``: from a list uniformly, from a range uniformly or
(``log: true``) log-uniformly; an integer field's range draws integers in [low, high].
An Optuna search draws from the same lists and ranges (``qlearn.experiment.sweep_optuna``).

The sweep folder::

    OUT/
      sweep.json          the resolved spec and its trials (a re-run must match it)
      table.csv, table.md per configuration: IQM and 95% bootstrap interval over seeds of
                          the final greedy return and the area under the curve
      learning_curves.png eval return of every configuration (mean over seeds, band)
      return_and_q.png    eval return and held-out max-Q, two panels
      runs/<trial>/       each trial's run folder (config.json, metrics.csv, checkpoints)
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qlearn.agents.algorithms import ALGORITHMS
from qlearn.errors import ConfigError, is_int, is_number
from qlearn.experiment.compare import value_label
from qlearn.experiment.run_folder import LOCK_NAME
from qlearn.loops.train_config import TrainConfig

SEARCHES = ("grid", "random", "optuna")
BACKENDS = ("local", "ray", "vmap")
TOP_LEVEL = ("env", "algo", "seeds", "search", "num_trials", "seed", "base", "space",
             "resources", "max_retries", "name", "backend", "pruner", "objective",
             "direction")
_DRAWN = ("random", "optuna")  # the searches that draw num_trials configurations
# search: optuna's own keys -> what they allow (the first is the default)
OPTUNA_KEYS = {"pruner": ("median", "hyperband", "none"),
               "objective": ("final_return", "auc_return"),
               "direction": ("maximize", "minimize")}
RESOURCES = ("num_cpus", "num_gpus")
RANGE_KEYS = ("low", "high", "log")
# TrainConfig fields a spec sets with its own top-level keys, never in base or space.
_RESERVED = ("env", "num_seeds")


class SpecError(ConfigError):
    """A bad sweep spec: one line naming the spec file, the field, the value and what is
    allowed (the CLI prints it as is)."""

    def __init__(self, source: str, field: str, value, allowed: str):
        self.source = source
        super().__init__(field, value, allowed)

    def as_flag(self, flag_names=None) -> str:
        return f"{self.source}: {self.field}={self.value!r}: {self.allowed}"


@dataclass(frozen=True)
class Trial:
    """One configuration of a sweep.

    Attributes:
      index: position in the sweep (0-based).
      overrides: field -> value of the searched fields (the base supplies the rest).
      label: the configuration's name in the table ("learning_rate=0.01, tau=1").
      folder: the run folder's name under OUT/runs/.
    """

    index: int
    overrides: dict
    label: str
    folder: str


@dataclass(frozen=True)
class Spec:
    """A validated sweep spec (see the module docstring)."""

    env: str
    algo: str
    seeds: int
    search: str
    num_trials: int
    seed: int
    base: dict
    space: dict
    num_cpus: float
    num_gpus: float
    max_retries: int
    name: str = ""
    backend: str = ""  # "" when the spec names none (the caller's, else "local")
    optuna: dict = dataclasses.field(default_factory=dict)  # pruner, objective, direction
    source: str = "spec"

    def as_dict(self) -> dict:
        """JSON-ready data (what sweep.json records; the source file's name excluded)."""
        data = dataclasses.asdict(self)
        del data["source"]
        return json.loads(json.dumps(data))


def load_spec(path: str | Path) -> Spec:
    """Read and validate a spec file (.yaml, .yml or .json)."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SpecError(source, "spec", source, f"cannot be read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise SpecError(source, "spec", source, f"is not UTF-8 text (byte "
                        f"0x{e.object[e.start]:02x} at offset {e.start})") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise SpecError(source, "spec", source, f"is not valid JSON ({e.msg} at line "
                            f"{e.lineno})") from None
    elif path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise SpecError(source, "spec", source, f"is not valid YAML{where}") from None
    else:
        raise SpecError(source, "spec", source, "allowed file types: .yaml, .yml, .json")
    return parse_spec(data, source)


def _fields(algo: str) -> dict[str, Any]:
    """Field name -> default of the agent config of ``algo`` and of TrainConfig."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)
                if f.name not in _RESERVED}
    config_class = ALGORITHMS[algo].config_class
    defaults.update({f.name: f.default for f in dataclasses.fields(config_class)})
    return defaults


def _coerce(source: str, where: str, value, default):
    """``value`` as the type of the field whose default is ``default`` (YAML reads 1e-3 as
    a string and 0.5e-2 as a float; a list is a tuple of layer sizes)."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise SpecError(source, where, value, "must be true or false")
    if isinstance(default, int):
        if is_int(value):
            return int(value)
        raise SpecError(source, where, value, "must be an integer")
    if isinstance(default, float):
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        elif is_number(value):
            return float(value)
        raise SpecError(source, where, value, "must be a number")
    if isinstance(default, tuple):
        if isinstance(value, (list, tuple)) and all(is_int(v) for v in value):
            return tuple(int(v) for v in value)
        raise SpecError(source, where, value, "must be a list of integers, e.g. [64, 64]")
    if isinstance(value, str):
        return value
    raise SpecError(source, where, value, "must be a string")


def _integer(source, field, value, minimum):
    if not is_int(value) or value < minimum:
        raise SpecError(source, field, value, f"must be an integer >= {minimum}")
    return int(value)


def parse_spec(data, source: str = "spec") -> Spec:
    """Validate spec data (a dict, as read from YAML or JSON); SpecError if bad.

    Checks the structure, the field names and the types of values; the values
    themselves are checked by each trial's config validation (``api.sweep`` does it for
    every trial before any is trained).
    """
    if not isinstance(data, dict):
        raise SpecError(source, "spec", type(data).__name__, "must be a mapping of keys "
                        f"({', '.join(TOP_LEVEL)})")
    for key in data:
        if key not in TOP_LEVEL:
            raise SpecError(source, str(key), data[key], f"unknown key; allowed: "
                            f"{', '.join(TOP_LEVEL)}")
    algo = data.get("algo", "dqn")
    if algo not in ALGORITHMS:
        raise SpecError(source, "algo", algo, f"allowed: {', '.join(ALGORITHMS)}")
    env = data.get("env", TrainConfig.env)
    if not isinstance(env, str) or not env:
        raise SpecError(source, "env", env, "must be an environment id")
    seeds = _integer(source, "seeds", data.get("seeds", 1), 1)
    search = data.get("search", "grid")
    if search not in SEARCHES:
        raise SpecError(source, "search", search, f"allowed: {', '.join(SEARCHES)}")
    if search in _DRAWN:
        if "num_trials" not in data:
            raise SpecError(source, "num_trials", None, f"required by search: {search} "
                            "(an integer >= 1)")
        num_trials = _integer(source, "num_trials", data["num_trials"], 1)
    elif "num_trials" in data:
        raise SpecError(source, "num_trials", data["num_trials"], "only for search: random "
                        "or optuna (a grid has as many trials as combinations)")
    else:
        num_trials = 0
    seed = _integer(source, "seed", data.get("seed", 0), 0)
    defaults = _fields(algo)
    base = data.get("base") or {}
    if not isinstance(base, dict):
        raise SpecError(source, "base", base, "must be a mapping of field: value")
    space = data.get("space")
    if not isinstance(space, dict) or not space:
        raise SpecError(source, "space", space, "must be a non-empty mapping of field: "
                        "list of values" + (" or {low, high, log}" if search in _DRAWN
                                            else ""))

    def check_name(section, name):
        if name in _RESERVED:
            raise SpecError(source, f"{section}.{name}", None, "set by the spec's own key "
                            f"({'env' if name == 'env' else 'seeds'}), not here")
        if name not in defaults:
            raise SpecError(source, f"{section}.{name}", None, f"unknown config field of "
                            f"{algo}; allowed: {', '.join(sorted(defaults))}")

    resolved_base = {}
    for name, value in base.items():
        check_name("base", name)
        resolved_base[name] = _coerce(source, f"base.{name}", value, defaults[name])
    resolved_space = {}
    for name, values in space.items():
        check_name("space", name)
        where = f"space.{name}"
        if name in base:
            raise SpecError(source, where, values, "is also in base; give it in one place")
        if isinstance(values, dict):
            resolved_space[name] = _parse_range(source, where, values, defaults[name], search)
            continue
        if not isinstance(values, list):
            raise SpecError(source, where, values, "must be a list of values"
                            + (" or {low, high, log}" if search in _DRAWN else ""))
        if not values:
            raise SpecError(source, where, values, "must list at least one value")
        items = [_coerce(source, where, v, defaults[name]) for v in values]
        if len(set(items)) != len(items):
            raise SpecError(source, where, values, "lists a value more than once")
        resolved_space[name] = items
    resources = data.get("resources") or {}
    if not isinstance(resources, dict):
        raise SpecError(source, "resources", resources, "must be a mapping with "
                        f"{', '.join(RESOURCES)}")
    for key in resources:
        if key not in RESOURCES:
            raise SpecError(source, f"resources.{key}", resources[key],
                            f"unknown key; allowed: {', '.join(RESOURCES)}")
    num_cpus = _resource(source, "num_cpus", resources.get("num_cpus", 1))
    num_gpus = _resource(source, "num_gpus", resources.get("num_gpus", 0))
    max_retries = _integer(source, "max_retries", data.get("max_retries", 3), 0)
    name = data.get("name", "")
    if not isinstance(name, str):
        raise SpecError(source, "name", name, "must be a string")
    backend = data.get("backend", "")
    if "backend" in data and backend not in BACKENDS:
        raise SpecError(source, "backend", backend, f"allowed: {', '.join(BACKENDS)}")
    return Spec(env=env, algo=algo, seeds=seeds, search=search, num_trials=num_trials,
                seed=seed, base=resolved_base, space=resolved_space, num_cpus=num_cpus,
                num_gpus=num_gpus, max_retries=max_retries, name=name, backend=backend,
                optuna=_optuna_options(data, search, source), source=source)


def _optuna_options(data: dict, search: str, source: str) -> dict:
    for key in (k for k in OPTUNA_KEYS if k in data):
        if search != "optuna":
            raise SpecError(source, key, data[key], "only for search: optuna")
        if data[key] not in OPTUNA_KEYS[key]:
            raise SpecError(source, key, data[key], f"allowed: {', '.join(OPTUNA_KEYS[key])}")
    return {k: data.get(k, v[0]) for k, v in OPTUNA_KEYS.items()} if search == "optuna" else {}


def _resource(source, key, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value) or value < 0:
        raise SpecError(source, f"resources.{key}", value, "must be a number >= 0")
    return float(value)


def _parse_range(source, where, values: dict, default, search) -> dict:
    """A range {low, high, log} of a number field (random and optuna searches)."""
    if search not in _DRAWN:
        raise SpecError(source, where, values, "a range is only for search: random or "
                        "optuna; a grid takes a list of values")
    for key in values:
        if key not in RANGE_KEYS:
            raise SpecError(source, f"{where}.{key}", values[key],
                            f"unknown key; allowed: {', '.join(RANGE_KEYS)}")
    if isinstance(default, bool) or not isinstance(default, (int, float)):
        raise SpecError(source, where, values, "a range needs a number field; give a list")
    if "low" not in values or "high" not in values:
        raise SpecError(source, where, values, "a range needs low and high")
    low = _coerce(source, f"{where}.low", values["low"], default)
    high = _coerce(source, f"{where}.high", values["high"], default)
    log = values.get("log", False)
    if not isinstance(log, bool):
        raise SpecError(source, f"{where}.log", log, "must be true or false")
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise SpecError(source, where, values, "needs finite low <= high")
    if log and low <= 0:
        raise SpecError(source, f"{where}.low", low, "must be > 0 with log: true")
    return {"low": low, "high": high, "log": log, "integer": isinstance(default, int)}


def value_text(value) -> str:
    """A searched value as labels and tables show it."""
    return value_label(value, float_digits=4)


def _draw(rng: np.random.Generator, values):
    """One random-search draw from a list or a range."""
    if isinstance(values, list):
        return values[int(rng.integers(len(values)))]
    low, high = values["low"], values["high"]
    if values["log"]:
        x = float(np.exp(rng.uniform(math.log(low), math.log(high))))
    else:
        x = float(rng.uniform(low, high))
    if values["integer"]:
        return int(min(max(round(x), low), high))
    return x


def expand(spec: Spec) -> list[Trial]:
    """The trials of a spec: the grid's combinations in order, or the random draws."""
    names = list(spec.space)
    if spec.search == "grid":
        combos = list(itertools.product(*(spec.space[n] for n in names)))
    else:
        rng = np.random.default_rng(spec.seed)
        combos = [tuple(_draw(rng, spec.space[n]) for n in names)
                  for _ in range(spec.num_trials)]
    trials, seen = [], set()
    for index, combo in enumerate(combos):
        trials.append(make_trial(index, dict(zip(names, combo)), seen))
    return trials


def make_trial(index: int, overrides: dict, seen: set) -> Trial:
    """The trial ``index`` with these values: its label (made unique against ``seen``,
    to which it is added: a search may draw a configuration again) and folder name."""
    label = ", ".join(f"{n}={value_text(v)}" for n, v in overrides.items())
    if label in seen:
        label += f" (trial {index})"
    seen.add(label)
    folder = f"{index:03d}-" + "".join(
        c if c.isalnum() or c in "._=-" else "_" for c in label.replace(", ", "-"))
    return Trial(index, overrides, label, folder)


def options(spec: Spec, trial: Trial) -> dict:
    """The keyword options of ``api.make_configs`` for one trial."""
    return {**spec.base, **trial.overrides, "env": spec.env, "num_seeds": spec.seeds}


def record(spec: Spec, trials: list[Trial]) -> dict:
    """What sweep.json holds."""
    return json.loads(json.dumps({"spec": spec.as_dict(), "trials": [
        {"index": t.index, "label": t.label, "folder": t.folder, "overrides": t.overrides}
        for t in trials]}))


# Keys of a spec that do not change any trial's results: a re-run may change them.
_SCHEDULING = ("num_cpus", "num_gpus", "max_retries", "name", "backend")


def _results_part(data: dict) -> dict:
    spec = data.get("spec") if isinstance(data, dict) else None
    if not isinstance(spec, dict):
        return {}
    kept = {k: v for k, v in spec.items() if k not in _SCHEDULING}
    if kept.get("search") == "optuna":  # a search may go on to more trials
        kept.pop("num_trials", None)
    return {"spec": kept, "trials": data.get("trials")}


def check_folder(out: Path, spec: Spec, trials: list[Trial]) -> bool:
    """Whether ``out`` already holds this sweep (True: a re-run continues it). SpecError
    when it holds another sweep (other trials, or other values of anything but the
    resources, max_retries and name) or something else."""
    path = Path(out) / "sweep.json"
    if not path.exists():
        if Path(out).exists() and any(p.name != LOCK_NAME for p in Path(out).iterdir()):
            raise SpecError(spec.source, "out", str(out), "is not empty and holds no sweep; "
                            "choose another folder")
        return False
    try:
        found = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise SpecError(spec.source, "out", str(out), "has a corrupt sweep.json") from None
    if _results_part(found) != _results_part(record(spec, trials)):
        raise SpecError(spec.source, "out", str(out), "holds another sweep (its sweep.json "
                        "differs from this spec); choose another folder")
    return True
