"""A MinAtar suite job trained with one change, to test a finding's explanation.

A finding beside the suite's tables (``benchmarks/results/minatar/findings/``) that names a
cause is checked by training the suite's own job (``minatar_suite.resolve``: the preset,
1M env steps, 3 seeds, an evaluation every 50k) with that one thing changed. The result
file goes to ``benchmarks/results/minatar/diagnostics/<change>/<job>.jsonl``, in the
suite's format, apart from the suite's own files; a stopped job resumes as the suite's do.

Changes:

* ``input-255``: the MinAtar CNN divides its observations by 255 before its first layer,
  as purejaxql's ``QNetwork`` does. MinAtar's observations are 0/1 grids, so its first
  layer then sees 0 or 1/255; qlearn's network takes them as they are.
* ``he-normal``: the convolution's and the dense layer's kernels start He-normal (as
  purejaxql's) instead of LeCun-normal (Flax's default, qlearn's); the convolution is
  Flax's ``nn.Conv``, the same function as qlearn's ``PatchConv``.
* ``time-limit-terminates``: the game's time limit ends an episode as a termination (no
  bootstrap), as in training loops on the old gymnax API, whose one ``done`` flag
  stood for both; qlearn's targets bootstrap through a truncation.

Several changes apply together (``--change input-255 he-normal``: purejaxql's network;
the folder is named ``input-255+he-normal``). ``--set FIELD=VALUE`` changes a field of the
job's agent config instead (``--set train_period=4``: DQN's preset with rainbow-minatar's
update schedule; folder ``train_period=4``), alone or beside network changes.

    python benchmarks/minatar_diagnose.py --change input-255 --jobs Asterix-MinAtar__pqn
    python benchmarks/minatar_diagnose.py --set train_period=4 --jobs Breakout-MinAtar__dqn
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minatar_suite  # noqa: E402

DIAGNOSTICS = minatar_suite.RESULTS / "diagnostics"


def network(changes: list[str]) -> type:
    """The MinAtar CNN with ``changes`` made (a subclass of qlearn's; same parameters
    unless "he-normal", which names its convolution as ``nn.Conv`` does)."""
    import flax.linen as nn
    import jax.numpy as jnp

    from qlearn.networks import cnn
    from qlearn.networks.heads import q_head
    from qlearn.networks.mlp import normalise

    scale = 1 / 255.0 if "input-255" in changes else 1.0

    class Changed(cnn.MinAtarQNetwork):
        @nn.compact
        def __call__(self, obs, train: bool = False, fractions=None):
            x = obs.astype(jnp.float32) * scale
            if "he-normal" not in changes:
                return super().__call__(x, train, fractions)
            he = nn.initializers.he_normal()
            x = nn.Conv(16, (3, 3), padding="VALID", kernel_init=he)(x)
            x = nn.relu(normalise(self.norm, x, train)).reshape((x.shape[0], -1))
            x = nn.relu(normalise(self.norm, nn.Dense(128, kernel_init=he)(x), train))
            return q_head(x, self.num_actions, self.dueling, self.num_atoms, self.noisy,
                          fractions, self.embedding_dim)

    return Changed


def time_limit_terminates(make):
    """``make`` (gymnax_modules.make) with each env's time limit made a termination: the
    same game, whose ``terminated`` is also true where ``truncated`` is."""
    import jax.numpy as jnp

    def changed(env_id: str):
        env, params = make(env_id)

        class Ended(type(env)):
            def step_env(self, key, state, action, params):
                obs, state, reward, terminated, info = super().step_env(key, state, action,
                                                                        params)
                return (obs, state, reward,
                        jnp.logical_or(terminated, self.is_truncated(state, params)), info)

        env.__class__ = Ended
        return env, params

    return changed


NETWORK_CHANGES = ("input-255", "he-normal")
CHANGES = (*NETWORK_CHANGES, "time-limit-terminates")


def apply(changes: list[str]) -> None:
    """Every MinAtar CNN built from here on is ``network(changes)`` (if a network change is
    among them), every gymnax env is made with ``time_limit_terminates`` (if asked)."""
    from qlearn.envs import gymnax_modules
    from qlearn.networks import catalog

    if any(change in NETWORK_CHANGES for change in changes):
        catalog.MinAtarQNetwork = network(changes)
    if "time-limit-terminates" in changes:
        gymnax_modules.make = time_limit_terminates(gymnax_modules.make)


def field_value(text: str):
    """A ``--set`` value: a JSON number, true/false or null, else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_sets(parser: argparse.ArgumentParser, items: list[str]) -> dict:
    """``--set`` items FIELD=VALUE as {field: value} (a one-line error otherwise)."""
    sets = {}
    for item in items:
        name, equals, value = item.partition("=")
        if not equals or not name:
            parser.error(f"--set {item!r}: expected FIELD=VALUE, e.g. train_period=4")
        sets[name] = field_value(value)
    return sets


def main(argv: list[str] | None = None) -> int:
    from qlearn.errors import ConfigError

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--change", nargs="+", default=[], choices=CHANGES,
                        help="network or env changes")
    parser.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                        help="agent config fields changed (e.g. train_period=4)")
    parser.add_argument("--jobs", nargs="+", required=True,
                        help="suite jobs, game__algo (minatar_suite.py --list)")
    args = parser.parse_args(argv)
    if not args.change and not args.set:
        parser.error("nothing to change: give --change, --set or both")
    sets = parse_sets(parser, args.set)
    changes = [c for c in CHANGES if c in args.change]
    if changes:
        # qlearn's program cache finds a traced program by the configs and qlearn's
        # source files, not by a class swapped in at run time: a changed run neither
        # reads nor writes it (nor JAX's compilation cache, which the same folder holds)
        os.environ["QLEARN_CACHE_DIR"] = ""
    for job in args.jobs:  # an unknown job or field: one line, before anything trains
        game, algo = minatar_suite.split_job(job)
        try:
            minatar_suite.resolve(game, algo, minatar_suite.TOTAL_STEPS, minatar_suite.SEEDS,
                                  sets)
        except ConfigError as error:
            parser.error(f"--set on {job}: {error}")
    if changes:
        apply(changes)
    name = "+".join([*changes, *(f"{field}={value}" for field, value in sets.items())])
    folder = DIAGNOSTICS / name
    folder.mkdir(parents=True, exist_ok=True)
    status = 0
    for job in args.jobs:
        if (folder / f"{job}.jsonl").exists():
            print(json.dumps({"job": job, "skipped": "result file exists"}), flush=True)
            continue
        command = "python benchmarks/minatar_diagnose.py" + \
            (f" --change {' '.join(changes)}" if changes else "") + \
            (f" --set {' '.join(args.set)}" if sets else "") + f" --jobs {job}"
        status = status or minatar_suite.run_job(job, folder, minatar_suite.TOTAL_STEPS,
                                                 minatar_suite.SEEDS, command, sets)
    return status


if __name__ == "__main__":
    sys.exit(main())
