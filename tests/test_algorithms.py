"""The algorithms are registry rows: nothing outside the agents guesses an algorithm's
kind from attributes, every row's config is exported and satisfies its protocol, and the
CLI, the presets and the docs read the rows."""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

import pytest

import qlearn
from qlearn.agents import algorithms, refusals
from qlearn.agents.algorithms import ALGORITHMS, ReplayOptions, RolloutOptions

SRC = Path(qlearn.__file__).parent
DOCS = Path(__file__).parent.parent / "docs"
# Names that, as a probe's subject, mean an agent or a config.
_SUBJECTS = ("agent", "config")
_CLASSES = {row.config_class.__name__ for row in ALGORITHMS.values()} | {
    row.agent.split(":")[1] for row in ALGORITHMS.values()}


def _subject(node) -> str:
    """The source text of a probe's first argument, lower-case."""
    return ast.unparse(node).lower()


def probes(tree) -> list[tuple[int, str]]:
    """(line, text) of every hasattr, and every getattr of a named attribute (a string
    literal: reading fields by a variable name is iterating over them), of an agent or a
    config, and every isinstance against an algorithm's config or agent class, in a
    module's tree."""
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
            continue
        name, args = node.func.id, node.args
        named = len(args) >= 2 and isinstance(args[1], ast.Constant)
        if (name == "hasattr" or (name == "getattr" and named)) and any(
                word in _subject(args[0]) for word in _SUBJECTS):
            found.append((node.lineno, ast.unparse(node)))
        elif name == "isinstance" and len(args) == 2 and any(
                cls in ast.unparse(args[1]) for cls in _CLASSES):
            found.append((node.lineno, ast.unparse(node)))
    return found


@pytest.mark.unit
def test_the_probe_finder_finds_probes():
    tree = ast.parse("hasattr(agent_config, 'rollout_steps')\n"
                     "getattr(self.agent.config, 'n_step', 1)\n"
                     "isinstance(self.agent, dqn.DQN)\n"
                     "isinstance(value, bool)\ngetattr(args, name)\n"
                     "getattr(config, field.name)\n")
    assert [line for line, _ in probes(tree)] == [1, 2, 3]


@pytest.mark.unit
def test_no_module_probes_an_algorithm_kind():
    # Every layer reads the registry row and the option protocols instead.
    found = []
    for path in sorted(SRC.rglob("*.py")):
        found += [f"{path.relative_to(SRC)}:{line}: {text}"
                  for line, text in probes(ast.parse(path.read_text()))]
    assert found == []


@pytest.mark.unit
def test_every_algorithm_is_exported_and_its_config_satisfies_its_protocol():
    for row in ALGORITHMS.values():
        assert getattr(qlearn, row.config_class.__name__) is row.config_class
        config = row.config_class()
        config.validate()
        assert algorithms.algorithm_of(config) is row and algorithms.algo_name(config) == \
            row.name
        protocol = ReplayOptions if row.replay else RolloutOptions
        for name in typing.get_type_hints(protocol):
            assert hasattr(config, name), (row.name, name)
        assert row.agent_class().__name__ == row.agent.split(":")[1]
        assert row.data in (algorithms.REPLAY, algorithms.ROLLOUT)
        assert row.actions in (algorithms.DISCRETE, algorithms.CONTINUOUS)
        known = {f.name for f in dataclasses.fields(qlearn.TrainConfig)}
        assert set(row.train_defaults) <= known


@pytest.mark.edge
def test_an_unknown_algorithm_or_config_is_one_line():
    with pytest.raises(qlearn.ConfigError) as error:
        algorithms.algorithm("sarsa")
    assert error.value.field == "algo" and "qr_dqn" in str(error.value)
    with pytest.raises(qlearn.ConfigError):
        algorithms.algorithm_of(object())


@pytest.mark.unit
def test_cli_choices_presets_and_titles_come_from_the_registry(run_cli):
    from qlearn.cli import build_parser

    parser = build_parser()
    train = next(action for action in parser._subparsers._group_actions[0].choices[
        "train"]._actions if action.dest == "algo")
    assert tuple(train.choices) == tuple(ALGORITHMS)
    code, out, _ = run_cli(["presets"])
    assert code == 0
    for name, preset in qlearn.presets.PRESETS.items():
        line = next(line for line in out.splitlines() if line.split()[:1] == [name])
        assert ALGORITHMS[qlearn.presets.algo_of(name)].title in line
        assert preset["summary"] in " ".join(out.split())
    code, out, _ = run_cli(["algos"])
    assert code == 0 and all(row.title in out for row in ALGORITHMS.values())


@pytest.mark.edge
def test_a_preset_of_another_algorithm_is_refused_in_one_line(run_cli):
    code, _, err = run_cli(["train", "--algo", "pqn", "--preset", "qr-dqn-minatar",
                            "--env", "Breakout-MinAtar"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "is a preset of qr_dqn, not pqn" in err


# The options that trigger each row of the refusal table (every row has one).
TRIGGERS = {
    "norm is batch_norm": dict(norm="batch_norm"),
    "distributional with a correction": dict(distributional=True, n_step=2,
                                             multi_step_correction="retrace"),
    "ez_greedy with a correction": dict(exploration="ez_greedy", n_step=2,
                                        multi_step_correction="retrace"),
    "distributional (C51) on a quantile algorithm": dict(distributional=True),
    "a quantile algorithm with a correction": dict(n_step=2,
                                                   multi_step_correction="tree_backup"),
    "a quantile algorithm with target_epsilon > 0": dict(target_epsilon=0.2),
    "IQN with noisy nets": dict(noisy_nets=True),
}


@pytest.mark.unit
def test_each_refusal_in_the_table_fires_with_its_message():
    assert sorted(TRIGGERS) == sorted(row.when for row in refusals.REFUSALS)
    for row in refusals.REFUSALS:
        for cls in (qlearn.DQNConfig, qlearn.QRDQNConfig, qlearn.IQNConfig):
            config = cls(**TRIGGERS[row.when])
            if cls().value_head not in row.applies[0]:
                continue
            with pytest.raises(qlearn.ConfigError) as error:
                config.validate()
            assert (error.value.field, error.value.allowed) == (row.field, row.message), \
                (cls.__name__, row.when)


@pytest.mark.unit
def test_the_docs_tables_of_algorithms_and_refusals_are_the_code_s():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_tables", DOCS / "make_tables.py")
    make_tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_tables)
    for name, (page, table) in make_tables.tables().items():
        text = page.read_text()
        assert make_tables.render(text, name, table) == text, f"run docs/make_tables.py ({name})"
    assert refusals.markdown() in (DOCS / "guide" / "options.md").read_text()
    assert algorithms.markdown() in (DOCS / "howto" / "choose-algorithm.md").read_text()


@pytest.mark.unit
def test_qlearn_envs_lists_every_known_id_once_with_its_preset(run_cli):
    from qlearn.cli import catalog
    from qlearn.envs import probes, registry

    code, out, _ = run_cli(["envs"])
    assert code == 0
    listed = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    native = [i for title, loop, ids in catalog._families() if loop == "jax_native"
              for i in ids]
    assert sorted(native) == sorted(registry.known_ids()) and len(set(native)) == len(native)
    assert tuple(probes.PROBES) == catalog._PROBES
    assert set(native) <= set(listed)
    rows = [line.split() for line in out.splitlines()]
    assert ["Acrobot-v1", "preset", "acrobot"] in rows and ["CartPole-v1"] in rows
    assert ["ALE/Breakout-v5", "preset", "atari-nature"] in rows


@pytest.mark.unit
@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_qlearn_completion_prints_a_script_of_every_command(run_cli, shell, tmp_path):
    import shutil
    import subprocess

    code, out, err = run_cli(["completion", shell])
    assert code == 0, err
    for word in ("train", "gridworld", "envs", "--stop-at-return", "--learning-rate",
                 "--episodes"):
        assert word in out, word
    if shell == "bash" and shutil.which("bash"):
        script = tmp_path / "qlearn.bash"
        script.write_text(out)
        assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
