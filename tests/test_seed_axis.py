"""The seed axis of a JAX-native run (``qlearn.loops.skeleton.over_seeds``): vmapped over
several seeds; with one seed an unbatched program with the same layout and values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qlearn
from qlearn.loops import skeleton


def _layer(params, x, scale):
    """A toy layer: per-seed weights (``params``), shared ``scale`` (in_axes None)."""
    return {"y": jnp.tanh(x @ params["w"]) * scale, "n": jnp.sum(params["w"])}


def _args(num_seeds):
    key = jax.random.PRNGKey(3)
    params = {"w": jax.random.normal(key, (num_seeds, 5, 4))}
    x = jax.random.normal(jax.random.fold_in(key, 1), (num_seeds, 7, 5))
    return params, x, jnp.float32(2.0)


@pytest.mark.unit
@pytest.mark.parametrize("num_seeds", [1, 3])
def test_over_seeds_has_vmaps_layout_and_values(num_seeds):
    args = _args(num_seeds)
    got = jax.jit(skeleton.over_seeds(_layer, num_seeds, (0, 0, None)))(*args)
    want = jax.vmap(_layer, in_axes=(0, 0, None))(*args)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.unit
def test_one_seed_is_an_unbatched_program():
    # vmap over one seed makes every product a batched dot_general, which XLA's CPU
    # backend runs slower; over_seeds(…, 1, …) must leave no batching dimension
    def text(num_seeds):
        fn = skeleton.over_seeds(_layer, num_seeds, (0, 0, None))
        return jax.jit(fn).lower(*_args(num_seeds)).as_text()

    assert "batching_dims" in text(3)
    assert "dot_general" in text(1) and "batching_dims" not in text(1)


@pytest.mark.unit
@pytest.mark.filterwarnings("ignore:learning_starts")  # no gradient step: on purpose
def test_a_one_seed_run_keeps_the_seed_axis_and_learns_the_same_way():
    # the run's arrays keep their leading seed axis of size 1 (checkpoints, metrics); the
    # one-seed program rounds differently from seed 0 of a two-seed run, but the two
    # compute the same thing: same shapes, and the same first evaluation before learning
    options = dict(env="CartPole-v1", total_steps=2_048, eval_period=1_024,
                   num_eval_episodes=2, learning_starts=2_048, hidden_sizes=(16,))
    one = qlearn.train(seeds=1, **options)
    two = qlearn.train(seeds=2, **options)
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(two.params)):
        assert a.shape == (1,) + b.shape[1:]
        np.testing.assert_allclose(a[0], b[0], rtol=1e-6)  # no gradient step yet
    [first] = [row for row in two.metrics if row["seed"] == 0 and row["step"] == 1_024]
    assert one.metrics[0]["step"] == 1_024
    assert one.metrics[0]["eval_return_mean"] == first["eval_return_mean"]


@pytest.mark.unit
@pytest.mark.parametrize("env,preset", [("MountainCar-v0", "mountaincar"),
                                        ("CartPole-v1", "")])
def test_the_chunk_returns_the_types_it_takes_so_it_compiles_once(env, preset):
    # gymnax's MountainCar resets its velocity to a Python float: a weakly typed leaf in
    # the fresh state made the chunk program compile twice (4-5 s each on this CPU)
    from qlearn.experiment.configs import make_configs
    from qlearn.loops import jax_native

    agent, train = make_configs(env=env, preset=preset or None, total_steps=4_096,
                                eval_period=2_048)
    trainer = jax_native.make_trainer(agent, train)
    key, hyper = jax.random.PRNGKey(0), trainer.hyperparams
    state = jax.eval_shape(trainer.init, key, hyper)
    plan = (jnp.int32(0), jnp.int32(1), jnp.bool_(False))
    after, _ = jax.eval_shape(trainer.chunk, state, hyper, plan)
    types = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), tree)
    assert types(after) == types(state)
    assert not any(x.weak_type for x in jax.tree.leaves(state))
