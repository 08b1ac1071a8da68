"""MinAtar: the CNN's shapes, sticky actions (frequency, never across a reset), presets,
and a short run that beats a random policy."""

import dataclasses

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn import presets
from qlearn.agents.dqn import DQN, DQNConfig
from qlearn.cli import main
from qlearn.envs.sticky import StickyActions
from qlearn.errors import ConfigError
from qlearn.loops.jax_native import TrainConfig
from qlearn.networks.cnn import MinAtarQNetwork, NatureQNetwork


def _count_params(params):
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))


@pytest.mark.unit
def test_minatar_network_shapes_and_size():
    net = MinAtarQNetwork(num_actions=6)
    obs = jnp.zeros((5, 10, 10, 4))
    params = net.init(jax.random.PRNGKey(0), obs)
    assert net.apply(params, obs).shape == (5, 6)
    # conv 3x3x4x16 + 16, dense (8*8*16)x128 + 128, head 128x6 + 6 ('VALID' conv: 10 -> 8)
    assert _count_params(params) == (3 * 3 * 4 * 16 + 16) + (8 * 8 * 16 * 128 + 128) + \
        (128 * 6 + 6)


@pytest.mark.unit
def test_nature_network_shapes_and_size():
    net = NatureQNetwork(num_actions=4)
    obs = jnp.zeros((2, 4, 84, 84), jnp.uint8)
    params = net.init(jax.random.PRNGKey(0), obs)
    assert net.apply(params, obs).shape == (2, 4)
    # 84 -> 20 -> 9 -> 7; the 2015 paper's 1,686,180 weights for 4 actions
    expected = (8 * 8 * 4 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + \
        (7 * 7 * 64 * 512 + 512) + (512 * 4 + 4)
    assert _count_params(params) == expected == 1_686_180


@pytest.mark.edge
def test_dqn_builds_the_network_named_by_config():
    agent = DQN(DQNConfig(network="minatar_cnn"), num_actions=3)
    assert isinstance(agent.network, MinAtarQNetwork)


@pytest.mark.edge
def test_bad_network_is_a_one_line_config_error():
    with pytest.raises(ConfigError, match="network.*mlp, minatar_cnn, nature_cnn"):
        qlearn.api.make_configs(network="resnet")


def _executed_actions(p, num_envs=64, steps=200, seed=0):
    """Drive Breakout-MinAtar with uniformly random agent actions; return the agent's
    actions, the executed ones and the episode-start flags, each [steps, num_envs]."""
    env, params = gymnax.make("Breakout-MinAtar")
    env = StickyActions(env, p)
    key = jax.random.PRNGKey(seed)
    key, reset_key = jax.random.split(key)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, num_envs),
                                                     params)

    def step(state, key):
        act_key, step_key = jax.random.split(key)
        actions = jax.random.randint(act_key, (num_envs,), 0, env.num_actions)
        first = ~state.has_previous
        _, state, _, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(step_key, num_envs), state, actions, params)
        return state, (actions, info["executed_action"], first)

    _, out = jax.lax.scan(step, state, jax.random.split(key, steps))
    return [np.asarray(x) for x in out]


@pytest.mark.unit
def test_sticky_actions_repeat_with_probability_p_and_never_across_a_reset():
    p = 0.25
    agent, executed, first = _executed_actions(p)
    previous = np.concatenate([np.full((1, agent.shape[1]), -1), executed[:-1]], axis=0)
    stuck = (executed != agent)
    # An executed action that differs from the agent's is always the previous executed one.
    assert np.all(executed[stuck] == previous[stuck])
    # At an episode start nothing is repeated, though episodes did end during the run.
    assert first[1:].any()
    assert not stuck[first].any()
    # Frequency: a step sticks w.p. p; it shows as a difference when the agent's new action
    # differs from the previous one (probability 2/3 with 3 uniform actions).
    eligible = ~first & (agent != previous)
    rate = stuck[eligible].mean()
    n = eligible.sum()
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / n), (rate, n)


@pytest.mark.edge
def test_no_sticky_actions_at_p_zero():
    agent, executed, _ = _executed_actions(0.0, num_envs=8, steps=50)
    np.testing.assert_array_equal(agent, executed)


@pytest.mark.unit
def test_preset_sets_paper_values_and_flags_override(tmp_path):
    agent, train = qlearn.api.make_configs(env="Breakout-MinAtar", preset="minatar",
                                           learning_rate=1e-3)
    assert (agent.network, agent.batch_size, agent.buffer_size, agent.target_update_period,
            agent.learning_starts, agent.epsilon_end, agent.epsilon_decay_steps) == \
        ("minatar_cnn", 32, 100_000, 1_000, 5_000, 0.1, 100_000)
    assert agent.learning_rate == 1e-3  # explicit beats preset
    assert train.repeat_action_probability == 0.1 and train.preset == "minatar"
    with pytest.raises(ConfigError, match="preset"):
        qlearn.api.make_configs(env="Breakout-MinAtar", preset="nope")
    with pytest.raises(ConfigError, match="preset"):
        qlearn.api.make_configs(DQNConfig(), env="Breakout-MinAtar", preset="minatar")


@pytest.mark.parametrize("name", sorted(presets.PRESETS))
@pytest.mark.unit
def test_every_preset_names_real_fields_and_resolves_to_its_values(name):
    # Asserted here, not by the library's own check (an assert, gone under python -O).
    # A preset names the fields of its algorithm's config ("algo", DQN unless it says).
    preset = presets.PRESETS[name]
    agent_cls = qlearn.ALGORITHMS[presets.algo_of(name)].config_class
    for part, cls in (("agent", agent_cls), ("train", TrainConfig)):
        unknown = set(preset[part]) - {f.name for f in dataclasses.fields(cls)}
        assert not unknown, f"preset {name}: unknown {part} fields {sorted(unknown)}"
    agent_options, train_options = presets.resolve(name, {}, {})
    agent, train = agent_cls(**agent_options), TrainConfig(**train_options)
    agent.validate()
    for part, config in (("agent", agent), ("train", train)):
        for field, value in preset[part].items():
            assert getattr(config, field) == value, (name, part, field)
    assert train.preset == name


@pytest.mark.edge
def test_cli_preset_recorded_in_config_json(tmp_path, capsys):
    import json

    out = tmp_path / "run"
    # no --preset: a MinAtar id takes the minatar preset and says so in one line
    code = main(["train", "--env", "Breakout-MinAtar", "--total-steps",
                 "64", "--num-envs", "4", "--train-period", "4", "--learning-starts", "32",
                 "--eval-period", "64", "--num-eval-episodes", "1", "--num-heldout-states", "8",
                 "--buffer-size", "128", "--out", str(out), "--no-progress"])
    assert code == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "preset" in line]
    assert notes == ["qlearn: env Breakout-MinAtar takes preset 'minatar' (given options "
                     "override its values; preset 'none' for the plain defaults)"]
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["preset"] == "minatar"
    assert config["agent"]["network"] == "minatar_cnn"
    assert config["agent"]["buffer_size"] == 128  # the flag, not the preset's 100k
    assert config["train"]["repeat_action_probability"] == 0.1
    code = main(["train", "--env", "Breakout-MinAtar", "--preset", "nope"])
    assert code == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


@pytest.mark.unit
def test_a_preset_is_its_algorithms_and_none_keeps_the_chosen_algorithm(capsys):
    # `--preset none` with another algorithm builds that algorithm's config (a PQN-only
    # field is checked by PQNConfig, not refused as unknown); a named preset belongs to
    # one algorithm, and another's is refused in one line naming those allowed.
    assert main(["train", "--algo", "pqn", "--preset", "none", "--rollout-steps", "0"]) == 2
    assert capsys.readouterr().err.strip() == ("qlearn: error: --rollout-steps=0: must be an "
                                               "integer >= 1")
    assert main(["train", "--algo", "pqn", "--env", "Breakout-MinAtar", "--preset",
                 "minatar"]) == 2
    assert capsys.readouterr().err.strip() == ("qlearn: error: --preset='minatar': is a "
                                               "preset of dqn, not pqn; allowed with pqn: "
                                               "pqn-minatar")
    agent, _ = qlearn.api.make_configs("pqn", preset="none")
    assert type(agent).__name__ == "PQNConfig"
    agent, train = qlearn.api.make_configs("pqn", env="Breakout-MinAtar", preset="pqn-minatar")
    assert type(agent).__name__ == "PQNConfig" and train.num_envs == 128
    agent, _ = qlearn.api.make_configs(env="Breakout-MinAtar", preset="iqn-minatar")
    assert type(agent).__name__ == "IQNConfig" and agent.num_tau_samples == 64


@pytest.mark.unit
def test_env_presets_by_id():
    from qlearn import presets

    assert presets.for_env("Breakout-MinAtar") == "minatar"
    assert presets.for_env("ALE/Breakout-v5") == "atari-nature"
    assert presets.for_env("CartPole-v1") == ""  # the defaults are CartPole's own
    assert presets.for_env("Probe-TwoStep") == ""
    for env_id, name in presets.ENV_PRESETS.items():
        assert presets.for_env(env_id) == name and name in presets.PRESETS
    agent, train = presets.resolve("none", {"gamma": 0.5}, {"total_steps": 10})
    assert agent == {"gamma": 0.5} and train == {"total_steps": 10, "preset": ""}


def _random_policy_return(env_id, num_envs=64, steps=3_000):
    """Mean return of the episodes a uniformly random policy finishes."""
    env, params = gymnax.make(env_id)
    key = jax.random.PRNGKey(123)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

    def step(carry, key):
        state, running, total, count = carry
        act_key, step_key = jax.random.split(key)
        actions = jax.random.randint(act_key, (num_envs,), 0, env.num_actions)
        _, state, reward, terminated, truncated, _ = jax.vmap(
            env.step, in_axes=(0, 0, 0, None))(jax.random.split(step_key, num_envs), state,
                                               actions, params)
        running = running + reward
        done = terminated | truncated
        return (state, jnp.where(done, 0.0, running), total + jnp.sum(jnp.where(done, running, 0)),
                count + jnp.sum(done)), None

    zero = jnp.zeros(())
    (_, _, total, count), _ = jax.lax.scan(step, (state, jnp.zeros(num_envs), zero, zero),
                                           jax.random.split(key, steps))
    return float(total / count)


@pytest.mark.slow
@pytest.mark.learning
def test_short_minatar_breakout_run_beats_random():
    # A uniformly random policy scores about 0.5 per Breakout-MinAtar episode; 40k steps with
    # the MinAtar network and a larger step size already keep the ball in play longer.
    # Judged on the final evaluation (20 episodes at 40k steps): 4.55, 5.6, 4.4, 4.45 and
    # 4.25 on seeds 0-4.
    random_return = _random_policy_return("Breakout-MinAtar")
    assert 0.2 < random_return < 1.0
    result = qlearn.train(env="Breakout-MinAtar", preset="minatar", num_envs=8, train_period=8,
                          num_eval_episodes=20, total_steps=40_000, eval_period=20_000,
                          learning_starts=2_000, epsilon_decay_steps=20_000,
                          learning_rate=1e-3, buffer_size=40_000)
    final = result.metrics[-1]
    assert final["step"] == 40_000
    assert final["eval_return_mean"] > random_return + 1.0, (result.metrics, random_return)


@pytest.mark.edge
def test_patch_convolution_equals_flax_convolution():
    import flax.linen as nn

    from qlearn.networks.cnn import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 10, 10, 4))
    conv = nn.Conv(16, (3, 3), padding="VALID")
    params = conv.init(jax.random.PRNGKey(1), x)
    patch = PatchConv(16, (3, 3))
    assert jax.tree_util.tree_map(jnp.shape, patch.init(jax.random.PRNGKey(1), x)) == \
        jax.tree_util.tree_map(jnp.shape, params)
    np.testing.assert_allclose(patch.apply(params, x), conv.apply(params, x), atol=1e-5)
