"""Ape-X distributed actors (qlearn.distributed.apex): epsilons and the options' checks
(the replay shard in-process: tests/test_apex_shard.py), and on a local Ray instance: 2
actors + learner write a run folder and learn a probe's known Q-values; a killed actor
is restarted, resumes sending, and nothing is counted twice."""

import csv
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import qlearn
from qlearn.agents import dqn
from qlearn.cli import main
from qlearn.distributed import apex, apex_config, apex_workers
from qlearn.errors import ConfigError


@pytest.mark.unit
def test_apex_epsilons_by_hand():
    # Horgan et al. (2018): eps_i = 0.4 ** (1 + 7 i / (N - 1)); N = 3: 0.4, 0.4**4.5, 0.4**8.
    np.testing.assert_allclose(apex_workers.actor_epsilons(3, 0.4, 7.0),
                               [0.4, 0.016190861620062, 0.00065536], rtol=1e-6)
    assert apex_workers.actor_epsilons(1, 0.4, 7.0) == [0.4]
    hp = apex_workers.actor_hyperparams(dqn.hyperparams(dqn.DQNConfig()), 0.25)
    assert float(hp["epsilon_start"]) == float(hp["epsilon_end"]) == 0.25
    assert float(hp["learning_rate"]) == pytest.approx(dqn.DQNConfig().learning_rate)


@pytest.mark.unit
def test_sub_buffer_capacity_is_a_multiple_of_num_envs():
    assert apex_config.sub_buffer_capacity(20_000, 3, 16) == 6_656  # 6666 -> 416 * 16
    assert apex_config.sub_buffer_capacity(100, 2, 16) == 48


@pytest.mark.edge
def test_apex_options_are_checked():
    agent, train = qlearn.api.make_configs(env="CartPole-v1", loop="host")
    for options, field in ((dict(num_actors=0), "num_actors"),
                           (dict(num_actors=2, num_replay_shards=3), "num_replay_shards"),
                           (dict(apex_epsilon=1.5), "apex_epsilon"),
                           (dict(max_lag_steps=4), "max_lag_steps"),
                           (dict(num_actors=1000), "buffer_size")):
        with pytest.raises(ConfigError, match=field):
            apex.ApexConfig(**options).validate(agent, train)
    with pytest.raises(ConfigError, match="distributed"):
        qlearn.train(env="CartPole-v1", distributed="impala", total_steps=10)
    with pytest.raises(ConfigError, match="loop"):
        qlearn.train(env="CartPole-v1", distributed="apex", loop="jax_native")


@pytest.mark.edge
def test_cli_apex_flags_need_distributed(capsys):
    assert main(["train", "--num-actors", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "qlearn: error: --num-actors=2: needs --distributed apex"
    assert main(["train", "--distributed", "apex", "--num-replay-shards", "3"]) == 2
    assert "--num-replay-shards=3" in capsys.readouterr().err


@pytest.mark.edge
def test_missing_ray_is_a_one_line_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError) as error:
        apex_workers.ray_module()
    assert str(error.value) == ("distributed='apex': needs Ray; install it with "
                                "pip install 'qlearn[ray]'")


@pytest.mark.edge
def test_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path, capsys,
                                                                 monkeypatch):
    pytest.importorskip("ray")
    with socket.socket() as free:  # a port nothing listens on
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    out = tmp_path / "run"
    assert main(["train", "--distributed", "apex", "--ray-address", f"127.0.0.1:{port}",
                 "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"qlearn: error: --ray-address='127.0.0.1:{port}': no Ray cluster answers there")
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")  # Ray's variable is read too
    assert main(["train", "--distributed", "apex", "--out", str(out)]) == 2
    assert "no Ray cluster answers there" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.edge
def test_only_the_ray_runtime_module_imports_ray():
    src = Path(qlearn.__file__).parent
    importers = [str(p.relative_to(src)) for p in src.rglob("*.py")
                 if any(line.strip().startswith(("import ray", "from ray"))
                        for line in p.read_text().splitlines())]
    assert importers == ["distributed/ray_runtime.py"]
    code = ("import sys, qlearn, qlearn.api, qlearn.cli, qlearn.distributed.apex, "
            "qlearn.distributed.ray_sweep; "
            "qlearn.cli.build_parser(); assert 'ray' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.edge
def test_a_local_ray_start_that_times_out_is_tried_again(tmp_path, monkeypatch):
    # Ray gives its raylet 30 s to register; on a loaded machine the first start can miss
    # that. A stand-in host (no Ray) replies with Ray's timeout twice, then an address;
    # any other error is not retried.
    from qlearn.distributed import ray_runtime

    count = tmp_path / "starts"
    host = ("import json, sys, pathlib\n"
            f"p = pathlib.Path({str(count)!r}); n = len(p.read_text()) if p.exists() else 0\n"
            "p.write_text('x' * (n + 1))\n"
            "error = json.loads(sys.argv[1])['error']\n"
            "if n < 2 or error != 'The current node timed out during startup.':\n"
            "    print(json.dumps({'error': error}), flush=True); sys.exit(1)\n"
            "print(json.dumps({'address': 'here:1'}), flush=True); sys.stdin.read()\n")
    monkeypatch.setattr(ray_runtime, "_HOST_CODE", host)
    timeout = {"error": "The current node timed out during startup."}
    assert ray_runtime._start_local("test", "x", timeout) == "here:1"
    assert count.read_text() == "xxx"
    process = ray_runtime._LOCAL.pop("process")
    process.stdin.close()
    assert process.wait(30) == 0
    count.unlink()
    with pytest.raises(ConfigError, match="cannot start a local Ray instance \\(no port\\)"):
        ray_runtime._start_local("test", "x", {"error": "no port"})
    assert count.read_text() == "x"


# ----- on a local Ray instance -------------------------------------------------------------
@pytest.fixture
def local_ray(monkeypatch):
    # Started from a spawned process (ray_runtime.connect): this process has JAX's
    # threads and must not fork.
    ray = pytest.importorskip("ray")
    from qlearn.distributed import ray_runtime

    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    assert ray_runtime.connect("test", "local_ray", num_cpus=4, log_to_driver=False)
    yield ray
    ray_runtime.shutdown()


# Ape-X's actors race the learner: what the learner has seen at a given update depends on
# OS scheduling, so a learning threshold on CartPole or Pendulum is one a loaded machine can
# miss. Here the runs check counts, files and a probe with a known answer; the learning
# figures (CartPole, Pendulum returns per env step) live in benchmarks/apex.py.
@pytest.mark.edge
@pytest.mark.slow
def test_two_actors_and_a_learner_write_a_host_loop_run_folder(local_ray, tmp_path, capsys):
    out = tmp_path / "apex"
    code = main(["train", "--distributed", "apex", "--num-actors", "2", "--env", "CartPole-v1",
                 "--total-steps", "8000", "--eval-period", "4000", "--num-eval-episodes", "2",
                 "--out", str(out), "--no-progress"])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["distributed"]["kind"] == "apex" and config["distributed"]["num_actors"] == 2
    assert config["train"]["loop"] == "host"
    for name in ("checkpoints/final.msgpack", "checkpoints/best.msgpack", "learning_curve.png"):
        assert (out / name).exists(), name
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and int(rows[-1]["step"]) >= 8_000
    # CartPole returns are between 1 and 500 (each greedy episode lasts at least a step).
    assert all(1.0 <= float(r["eval_return_mean"]) <= 500.0 for r in rows), rows
    # The run folder is the host loop's: it loads and evaluates as one.
    assert qlearn.evaluate(out, episodes=2).shape == (1, 2)


def _two_step_probe():
    """A Gymnasium env class, defined in a function so that Ray's cloudpickle sends it by
    value (the actors cannot import this test module). obs [t]: from t = 0 the agent moves
    to t = 1 with reward 0; from t = 1 the episode terminates with reward 1, whatever the
    action. Q(t=0, .) = gamma, Q(t=1, .) = 1."""
    import gymnasium as gym

    class TwoStep(gym.Env):
        observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(1, np.float32), {}

        def step(self, action):
            self.t += 1
            return (np.full(1, min(self.t, 1), np.float32), float(self.t == 2), self.t == 2,
                    False, {})

    return TwoStep


@pytest.mark.learning
@pytest.mark.slow
def test_two_actors_and_a_learner_learn_the_known_q_of_a_two_step_probe(local_ray):
    # The answer does not depend on which actor's windows the learner saw first: every
    # window holds the same two transitions, and the learner does the updates due at the
    # accepted step count, so the outcome holds on a loaded machine too.
    config = apex.ApexConfig(num_actors=2)
    trainer, view, history = _probe_run(config, eval_period=4_000)
    assert int(view.step[0]) >= trainer.train_config.total_steps
    due = trainer._due(int(view.step[0]))  # the learner does its updates in calls of a few
    assert due - config.updates_per_call < trainer.learner_updates <= due
    params = jax.tree_util.tree_map(lambda x: x[0], view.agent.params)
    q = np.asarray(trainer.agent.network.apply(params, np.array([[0.0], [1.0]], np.float32)))
    np.testing.assert_allclose(q, [[PROBE_GAMMA, PROBE_GAMMA], [1.0, 1.0]], atol=0.01)
    assert history[-1]["eval_return_mean"][0] == pytest.approx(1.0)


PROBE_GAMMA = 0.9


def _probe_run(config, total_steps=4_000, eval_period=None, config_class=dqn.DQNConfig,
               **agent_options):
    """An Ape-X run on the two-step probe. Built directly: make_configs knows env ids
    only; the env here is a factory."""
    # a hard copy every 100 env steps, whatever the config class's default target
    agent = config_class(gamma=PROBE_GAMMA, hidden_sizes=(16,), batch_size=32,
                         learning_starts=200, train_period=2, target_update_period=100,
                         tau=1.0, **agent_options)
    train = qlearn.TrainConfig(env="TwoStepProbe", loop="host", num_envs=4,
                               total_steps=total_steps,
                               eval_period=eval_period or total_steps // 2,
                               num_eval_episodes=1, num_heldout_states=8)
    trainer = apex.make_trainer(agent, train, config, env=_two_step_probe())
    try:
        state, history = trainer.run()
        view = trainer.view(state)
    finally:
        trainer.close()
    return trainer, view, history


@pytest.mark.learning
@pytest.mark.slow
@pytest.mark.parametrize("name", ["qr_dqn", "iqn"])
def test_lock_step_quantile_runs_learn_the_probe(local_ray, name):
    # QR-DQN and IQN on Ape-X without a line of Ape-X of their own: the actors' initial
    # priorities are their quantile losses, the learner's targets their heads'.
    config = apex.ApexConfig(num_actors=2, lock_step=True, param_sync_period=64)
    trainer, view, history = _probe_run(config, config_class=qlearn.ALGORITHMS[
        name].config_class, prioritized_replay=True)
    params = jax.tree_util.tree_map(lambda x: x[0], view.agent.params)
    q = np.asarray(trainer.agent.q_values(params, np.array([[0.0], [1.0]], np.float32)))
    np.testing.assert_allclose(q, [[0.9, 0.9], [1.0, 1.0]], atol=0.03)
    assert history[-1]["eval_return_mean"][0] == pytest.approx(1.0)


@pytest.mark.learning
@pytest.mark.slow
def test_prioritised_lock_step_run_learns_the_probe_and_sends_priorities_back(local_ray):
    # Prioritised replay across two actors and two shards, with 2-step windows: the
    # actors give initial priorities, the learner weights its updates and sends new
    # priorities back; lock-step, so the outcome is the seed's. The probe's Q is known.
    config = apex.ApexConfig(num_actors=2, num_replay_shards=2, lock_step=True,
                             param_sync_period=64)
    trainer, view, history = _probe_run(config, prioritized_replay=True, n_step=2)
    params = jax.tree_util.tree_map(lambda x: x[0], view.agent.params)
    q = np.asarray(trainer.agent.network.apply(params, np.array([[0.0], [1.0]], np.float32)))
    np.testing.assert_allclose(q, [[0.9, 0.9], [1.0, 1.0]], atol=0.02)
    assert history[-1]["eval_return_mean"][0] == pytest.approx(1.0)
    calls = [shard["priority_updates"] for shard in trainer.final_report["shards"]]
    assert len(calls) == 2 and min(calls) > 0


@pytest.mark.learning
@pytest.mark.slow
def test_lock_step_runs_depend_on_the_seed_only_and_learn_the_probe(local_ray):
    # Lock-step: actors and learner take turns in a fixed order, so two runs are the same
    # run bit for bit (what a free run's learner sees depends on OS scheduling), and the
    # learning outcome is a fact of the seed, not of the machine's load.
    config = apex.ApexConfig(num_actors=2, lock_step=True, param_sync_period=64)
    runs = [_probe_run(config) for _ in range(2)]
    (trainer, view, history), (_, view_again, history_again) = runs
    for a, b in zip(jax.tree_util.tree_leaves(view.agent), jax.tree_util.tree_leaves(
            view_again.agent)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert runs[0][0].learner_updates == runs[1][0].learner_updates
    np.testing.assert_equal(history, history_again)
    # Every round stores one window of each actor: 2 x 8 x 4 = 64 env steps.
    assert int(view.step[0]) == 4_032 and int(view.step[0]) % 64 == 0
    due = trainer._due(int(view.step[0]))
    assert due - 4 < trainer.learner_updates <= due
    params = jax.tree_util.tree_map(lambda x: x[0], view.agent.params)
    q = np.asarray(trainer.agent.network.apply(params, np.array([[0.0], [1.0]], np.float32)))
    np.testing.assert_allclose(q, [[0.9, 0.9], [1.0, 1.0]], atol=0.01)
    assert [a["params_version"] > 0 for a in trainer.final_report["actors"]] == [True, True]


@pytest.mark.edge
@pytest.mark.slow
def test_lock_step_apex_run_resumes_from_its_checkpoint(local_ray, tmp_path):
    import os
    import signal

    from qlearn.errors import TrainingInterrupted
    from qlearn.experiment.driver import load_state

    options = dict(env="CartPole-v1", distributed="apex", num_actors=2, lock_step=True,
                   num_envs=4, total_steps=1_536, eval_period=512, checkpoint_period=512,
                   learning_starts=128, num_eval_episodes=1, num_heldout_states=16)
    whole = qlearn.train(out=tmp_path / "whole", **options)

    def interrupt(rows):
        if rows[0]["step"] >= 512:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted):
        qlearn.train(out=tmp_path / "cut", on_chunk=interrupt, **options)
    # Lock-step runs are the same run up to the interruption: the same checkpoint
    # (learner, every actor's replay, counts).
    agent, train = qlearn.api.make_configs(**{k: v for k, v in options.items()
                                             if k not in ("distributed", "num_actors",
                                                          "lock_step")}, loop="host")
    trainer = apex.make_trainer(agent, train, apex.ApexConfig(num_actors=2, lock_step=True))
    try:
        name = "checkpoints/step_000000000512.ckpt"
        saved = [load_state(trainer, tmp_path / run / name, "")[0] for run in ("whole", "cut")]
    finally:
        trainer.close()
    for a, b in zip(*(jax.tree_util.tree_leaves((s.agent, s.snapshots, s.step, s.updates))
                      for s in saved)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert saved[0].step == 512 and int(saved[0].snapshots[0]["accepted_steps"]) == 512
    resumed = qlearn.resume(tmp_path / "cut")
    steps = [row["step"] for row in resumed.metrics]
    assert steps == [row["step"] for row in whole.metrics] == [512, 1024, 1536]
    rows = (tmp_path / "cut" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3
    np.testing.assert_equal([r["eval_return_mean"] for r in resumed.metrics[:1]],
                            [r["eval_return_mean"] for r in whole.metrics[:1]])
    config = json.loads((tmp_path / "cut" / "config.json").read_text())
    assert config["distributed"]["lock_step"] is True


@pytest.mark.edge
@pytest.mark.slow
def test_free_prioritised_apex_run_resumes_to_its_end(local_ray, tmp_path):
    # Running free (the default), with prioritised shards: interrupted at a checkpoint
    # inside the run, the resumed run restores the shards' sum trees and runs to its
    # end. Judged on counts only (what the learner saw depends on scheduling); the lag
    # bound keeps the actors from finishing the run while the learner compiles.
    import os
    import signal

    from qlearn.errors import TrainingInterrupted

    options = dict(env="CartPole-v1", distributed="apex", num_actors=2, num_envs=4,
                   total_steps=4_096, eval_period=1_024, checkpoint_period=512,
                   max_lag_steps=256, learning_starts=128, num_eval_episodes=1,
                   num_heldout_states=16, prioritized_replay=True, n_step=2)
    seen = []

    def interrupt(rows):
        seen.extend(rows)
        if rows[0]["step"] >= 1_024:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted):
        qlearn.train(out=tmp_path / "run", on_chunk=interrupt, **options)
    assert seen[-1]["step"] < 4_096  # interrupted inside the run
    resumed = qlearn.resume(tmp_path / "run")
    steps = [row["step"] for row in resumed.metrics]
    assert steps[-1] >= 4_096 and steps == sorted(steps) and len(steps) >= 2


def _dummy_window(window_steps, num_envs):
    shape = (window_steps, num_envs)
    obs = np.zeros(shape + (4,), np.float32)
    return {"obs": obs, "action": np.zeros(shape, np.int32), "reward": np.zeros(shape, np.float32),
            "terminated": np.zeros(shape, bool), "next_obs": obs,
            "action_prob": np.ones(shape, np.float32), "last": np.zeros(shape, bool),
            "valid": np.ones(shape, bool), "first": np.zeros(shape, bool),
            "episode_end": np.zeros(shape, bool)}


@pytest.mark.slow
@pytest.mark.edge
def test_killed_actor_is_restarted_and_nothing_is_counted_twice(local_ray):
    ray = local_ray
    agent, train = qlearn.api.make_configs(env="CartPole-v1", loop="host", total_steps=12_000,
                                           eval_period=3_000, num_eval_episodes=2,
                                           num_heldout_states=32)
    # Two replay shards (one actor each), so the sharded path runs here too.
    config = apex.ApexConfig(num_actors=2, num_replay_shards=2)
    trainer = apex.make_trainer(agent, train, config)
    seen = {}

    def on_chunk(state, metrics):
        if seen:
            return
        seen["step"], seen["updates"] = state.step, trainer.learner_updates
        shard_0, shard_1 = (trainer.shards[trainer.shard_of[i]] for i in (0, 1))
        assert shard_0 != shard_1
        ray.kill(trainer.actors[0], no_restart=False)
        # The restarted actor registers a new incarnation and its windows are accepted.
        deadline = time.monotonic() + 120
        while not any(a[:2] == (0, 1) for a in ray.get(shard_0.report.remote())["accepted"]):
            assert time.monotonic() < deadline, "the killed actor never resumed sending"
            time.sleep(0.2)
        # A window sent twice (a retried add) is rejected and not counted.
        before = ray.get(shard_1.report.remote())
        meta = {"actor_id": 1, "incarnation": 0, "sequence": 0, "finished_return_sum": 0.0,
                "finished_count": 0}
        reply = ray.get(shard_1.add.remote(_dummy_window(config.window_steps, train.num_envs),
                                           meta))
        seen["duplicate_accepted"] = reply["accepted"]
        seen["rejected_before"] = before["rejected"]

    try:
        state, history = trainer.run(on_chunk=on_chunk)
        view = trainer.view(state)
    finally:
        trainer.close()
    reports = trainer.final_report["shards"]
    accepted = [a for report in reports for a in report["accepted"]]
    incarnations = {k: v for report in reports for k, v in report["incarnation"].items()}
    keys = [a[:3] for a in accepted]
    assert not seen["duplicate_accepted"]
    assert reports[trainer.shard_of[1]]["rejected"] >= seen["rejected_before"] + 1
    assert len(keys) == len(set(keys))  # each (actor, incarnation, sequence) once
    # The counter is the number of distinct accepted transitions.
    assert int(view.step[0]) == sum(a[3] for a in accepted) == sum(
        report["accepted_steps"] for report in reports)
    assert int(view.step[0]) >= train.total_steps
    assert incarnations == {0: 1, 1: 0}
    assert any(a[:2] == (0, 1) for a in accepted)
    # Training went on after the kill, at the configured replay ratio.
    assert trainer.learner_updates > seen["updates"]
    due = trainer._due(int(view.step[0]))
    assert due - config.updates_per_call < trainer.learner_updates <= due
    assert len(history) == 4 and all(np.isfinite(h["eval_return_mean"][0]) for h in history)


@pytest.mark.slow
@pytest.mark.edge
def test_actors_free_of_the_learner_run_past_several_chunks(local_ray):
    # max_lag_steps = 0: actors are not held to the learner's ratio and may pass
    # total_steps while chunks of the plan remain; the count freezes there, the learner
    # does the updates due at the frozen count, and every planned evaluation happens.
    agent, train = qlearn.api.make_configs(env="CartPole-v1", loop="host", total_steps=3_000,
                                           eval_period=500, num_eval_episodes=1,
                                           num_heldout_states=16, learning_starts=256)
    trainer = apex.make_trainer(agent, train, apex.ApexConfig(num_actors=1, max_lag_steps=0))
    plans = trainer.chunk_plans(0)
    try:
        state, history = trainer.run()
        view = trainer.view(state)
    finally:
        trainer.close()
    assert len(history) == len(plans) and all(h["evaluated"][0] for h in history)
    final = int(view.step[0])
    assert final >= train.total_steps
    assert final == trainer.final_report["accepted_steps"]
    assert trainer._due(final) - 4 < trainer.learner_updates <= trainer._due(final)
    # The actor sent every counted step. (Whether it pulled parameters the learner
    # published after its start depends on scheduling here: a free actor on a fast CPU
    # finished all 3,000 steps first in CI on 2026-12-18. The lock-step test checks it.)
    (actor,) = trainer.final_report["actors"]
    assert actor["sent_steps"] >= final


@pytest.mark.edge
@pytest.mark.slow
def test_two_actors_and_a_learner_run_qt_opt_on_pendulum(local_ray):
    # The same layout with QT-Opt's CEM targets, box actions: Gymnasium's Pendulum-v1 on
    # the host loop. Counts and bounds only (see above: the learning figure is in
    # benchmarks/apex.py); Pendulum's reward per step is in [-16.3, 0], 200 steps an episode.
    from qlearn.agents.qt_opt import QTOptConfig

    result = qlearn.train(QTOptConfig(), env="Pendulum-v1", distributed="apex", num_actors=2,
                          total_steps=6_000, eval_period=3_000, num_eval_episodes=2)
    steps = [int(r["step"]) for r in result.metrics]
    returns = [r["eval_return_mean"] for r in result.metrics]
    assert len(steps) == 2 and steps[-1] >= 6_000, steps
    assert all(-16.3 * 200 <= r <= 0.0 for r in returns), returns
    assert all(np.isfinite(r["avg_max_q"]) for r in result.metrics), result.metrics
