"""The listing commands of ``qlearn``: ``algos`` (the registry's rows), ``presets`` (every
preset, its algorithm and what it is for) and ``envs`` (the environment ids by family,
their loop and the preset each takes). They read the registry, the presets and the id
tables only, so they start without JAX."""

from __future__ import annotations


def add_parsers(sub) -> None:
    """Add the listing commands to the subparsers ``sub``."""
    sub.add_parser("algos", help="list the algorithms (--algo NAME)",
                   description="Every algorithm qlearn trains, with its data source and "
                               "action kind.")
    sub.add_parser("presets", help="list the presets (--preset NAME)",
                   description="Every preset: its algorithm and what it is for. A preset "
                               "sets a paper's or a task's values; flags override them.")
    sub.add_parser("envs", help="list the environment ids (--env ID)",
                   description="The environment ids qlearn knows, by family, with the loop "
                               "that steps them and the preset --env picks for DQN.")
    completion = sub.add_parser(
        "completion", help="print a shell completion script (bash or zsh)",
        description="Print the completion script of every command and flag, made by shtab "
                    "(pip install 'qlearn[completion]'). bash: qlearn completion bash > "
                    "~/.local/share/bash-completion/completions/qlearn; zsh: qlearn "
                    "completion zsh > ~/.zfunc/_qlearn (a folder on $fpath).")
    completion.add_argument("shell", choices=("bash", "zsh"))


def _cmd_algos(args) -> int:
    from qlearn.agents.algorithms import ALGORITHMS

    width = max(len(name) for name in ALGORITHMS)
    for row in ALGORITHMS.values():
        kinds = f"{row.data}, {row.actions} actions"
        print(f"{row.name:<{width}}  {row.title:<7} {kinds:<30} {row.summary}")
    return 0


def _cmd_presets(args) -> int:
    from qlearn import presets
    from qlearn.agents.algorithms import ALGORITHMS

    width = max(len(name) for name in presets.PRESETS)
    for name, preset in presets.PRESETS.items():
        title = ALGORITHMS[presets.algo_of(name)].title
        print(f"{name:<{width}}  {title:<7} {preset['summary']}")
    return 0


# Families of ``qlearn envs``: title, the loop that steps them, and how to find the ids.
# Every id of gymnax's table appears once: MinAtar's, classic control's, then the rest.
_CLASSIC = ("CartPole-v1", "Pendulum-v1", "Acrobot-v1", "MountainCar-v0",
            "MountainCarContinuous-v0")


def _families() -> list[tuple[str, str, list[str]]]:
    from qlearn.envs.gymnax_modules import BUILTIN
    from qlearn.envs.tabular_ids import TABULAR_ALIASES, tabular_ids

    minatar = [i for i in BUILTIN if i.endswith("-MinAtar")]
    other = [i for i in BUILTIN if i not in minatar and i not in _CLASSIC
             and i != "MNISTBandit-bsuite"]
    return [
        ("classic control (gymnax)", "jax_native", list(_CLASSIC)),
        ("MinAtar (gymnax)", "jax_native", minatar),
        ("bsuite and misc (gymnax)", "jax_native", other),
        ("probes with known Q-values (qlearn)", "jax_native", list(_PROBES)),
        ("tabular models (qlearn; also qlearn tabular; -coords: (row, col) observations, "
         "else one-hot)", "jax_native",
         [i for i in tabular_ids() if i not in TABULAR_ALIASES]),
        ("Atari (ale-py): any ALE id, e.g.", "host", ["ALE/Breakout-v5", "ALE/Pong-v5"]),
        ("Gymnasium: any registered id, e.g.", "host", ["LunarLander-v3", "Taxi-v3"]),
    ]


# the probe ids (``qlearn.envs.probes.PROBES``, which imports JAX to build them)
_PROBES = ("Probe-Constant", "Probe-RewardByObs", "Probe-TwoStep", "Probe-RewardByAction",
           "Probe-TimeLimit", "Probe-Terminate5", "Probe-OffPolicy", "MaximizationBias",
           "Probe-ContinuousTwoStep")


def _cmd_envs(args) -> int:
    from qlearn import presets

    for title, loop, ids in _families():
        print(f"{title} [{loop} loop]")
        width = max(len(i) for i in ids)
        for env_id in ids:
            preset = presets.for_env(env_id, "dqn")
            print(f"  {env_id:<{width}}  preset {preset}" if preset else f"  {env_id}")
    return 0


# (``completion`` is handled in ``qlearn.cli``, which builds the whole parser)
HANDLERS = {"algos": _cmd_algos, "presets": _cmd_presets, "envs": _cmd_envs}
