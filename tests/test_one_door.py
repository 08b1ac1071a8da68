"""One door: ``qlearn train`` and ``qlearn.train`` resolve a request through the same
function (``qlearn.experiment.configs.resolve_run``), so the same inputs give the same
config.json from both: for every env with a preset of its own, and for Ape-X.

Each request stops where the run folder is claimed (the config.json it would hold is
captured there), so nothing is built or trained.
"""

from __future__ import annotations

import logging

import pytest

import qlearn
import qlearn.api as api
from qlearn.cli import main
from qlearn.errors import ConfigError

pytestmark = pytest.mark.unit


class _Claimed(Exception):
    pass


@pytest.fixture
def claimed(monkeypatch):
    """The config.json of every claimed run folder, in order; the request ends there."""
    seen = []

    def claim(out, config):
        seen.append(config)
        raise _Claimed

    monkeypatch.setattr(api, "claim", claim)
    return seen


# (algorithm, env id, the preset it takes)
OWN_PRESETS = [("dqn", "Acrobot-v1", "acrobot"), ("dqn", "MountainCar-v0", "mountaincar"),
               ("dqn", "LunarLander-v3", "lunarlander"), ("dqn", "Breakout-MinAtar", "minatar"),
               ("qr_dqn", "Asterix-MinAtar", "qr-dqn-minatar"),
               ("iqn", "Freeway-MinAtar", "iqn-minatar")]


def _cli(argv, out):
    with pytest.raises(_Claimed):
        main(["train", *argv, "--out", str(out), "--no-progress"])


@pytest.mark.parametrize("algo,env,preset", OWN_PRESETS, ids=[e for _, e, _ in OWN_PRESETS])
def test_an_env_preset_applies_alike_from_the_cli_and_python(algo, env, preset, claimed,
                                                             tmp_path, caplog, capsys):
    if env == "LunarLander-v3":
        pytest.importorskip("Box2D")  # gymnasium[box2d] builds it to check the spaces
    _cli(["--algo", algo, "--env", env, "--total-steps", "5000"], tmp_path / "cli")
    announced = [line for line in capsys.readouterr().err.splitlines() if "preset" in line]
    assert announced == [f"qlearn: env {env} takes preset '{preset}' (given options override "
                         f"its values; preset 'none' for the plain defaults)"]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="qlearn"), pytest.raises(_Claimed):
        qlearn.train(algo, env=env, total_steps=5000, out=tmp_path / "py")
    assert [r.getMessage() for r in caplog.records if r.name == "qlearn"] == \
        [announced[0].removeprefix("qlearn: ")]
    from_cli, from_python = claimed
    assert from_cli == from_python
    assert from_cli["train"]["preset"] == preset
    assert from_cli["train"]["total_steps"] == 5000  # the option over the preset's


def test_preset_none_and_a_config_object_keep_the_plain_defaults(claimed, tmp_path):
    _cli(["--env", "Acrobot-v1", "--preset", "none"], tmp_path / "cli")
    with pytest.raises(_Claimed):
        qlearn.train(env="Acrobot-v1", preset="none", out=tmp_path / "py")
    with pytest.raises(_Claimed):  # an agent config object is the whole agent config
        qlearn.train(qlearn.DQNConfig(), env="Acrobot-v1", out=tmp_path / "object")
    cli, python, config_object = claimed
    assert cli == python
    assert cli == config_object
    assert cli["train"]["preset"] == ""  # recorded as no preset
    plain = qlearn.DQNConfig()
    assert (cli["agent"]["learning_rate"], cli["agent"]["buffer_size"]) == \
        (plain.learning_rate, plain.buffer_size)


def test_apex_resolves_alike_from_the_cli_and_python(claimed, tmp_path):
    pytest.importorskip("ray")
    _cli(["--distributed", "apex", "--num-actors", "2", "--apex-epsilon", "0.3",
          "--total-steps", "3000"], tmp_path / "cli")
    with pytest.raises(_Claimed):
        qlearn.train(distributed="apex", num_actors=2, apex_epsilon=0.3, total_steps=3000,
                     out=tmp_path / "py")
    from_cli, from_python = claimed
    assert from_cli == from_python
    assert from_cli["train"]["loop"] == "host"
    assert from_cli["distributed"]["num_actors"] == 2
    assert from_cli["distributed"]["apex_epsilon"] == 0.3


def test_apex_options_and_loop_are_checked_in_the_one_place(capsys):
    with pytest.raises(ConfigError, match="num_actors=2: needs --distributed apex"):
        qlearn.train(num_actors=2)
    with pytest.raises(ConfigError, match="loop='jax_native': must be host"):
        qlearn.train(distributed="apex", loop="jax_native")
    assert main(["train", "--distributed", "apex", "--loop", "jax_native"]) == 2
    assert capsys.readouterr().err.strip() == (
        "qlearn: error: --loop='jax_native': must be host with distributed apex (its actors "
        "step Gymnasium envs)")
