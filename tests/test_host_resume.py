"""Resume on the host loop (Gymnasium envs): the checkpoint restores the learner, replay,
key, counters and bookkeeping exactly; the replay is written incrementally beside the
checkpoint; on resume the envs are reset and the episode in flight is cut (its newest
transition is marked last, frame replay stores its next frame), so no transition or
n-step window joins two episodes; the resumed run ends at the same step with one metrics
row per evaluation."""

import copy
import shutil

import jax
import numpy as np
import pytest
from gymnasium.wrappers import FrameStackObservation, TimeLimit

import qlearn
from qlearn.agents import dqn
from qlearn.experiment import checkpoint
from qlearn.experiment.driver import drive, load_state
from qlearn.loops import host, host_replay, host_state, select
from qlearn.loops.replay_files import ReplayFiles
from qlearn.replay import frames
from test_frame_replay import PatternEnv

CARTPOLE = dict(env="CartPole-v1", loop="host", num_envs=4, total_steps=1536,
                eval_period=512, checkpoint_period=512, learning_starts=128,
                buffer_size=800, train_period=16, num_eval_episodes=1,
                num_heldout_states=16)


def _leaves(tree):
    return jax.tree_util.tree_leaves_with_path(jax.device_get(tree))


def _assert_trees_equal(a, b, skip=()):
    a, b = dict(_leaves(a)), dict(_leaves(b))
    assert a.keys() == b.keys()
    for path in a:
        if jax.tree_util.keystr(path) in skip:
            continue
        np.testing.assert_array_equal(np.asarray(a[path]), np.asarray(b[path]),
                                      err_msg=jax.tree_util.keystr(path))


def _rows(rows):
    """Metrics rows without their wall-clock seconds (NaN compares equal)."""
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def _snapshot(trainer, state):
    """The whole state as numpy (replay included), a copy the run cannot change."""
    return copy.deepcopy(jax.device_get(host_state.to_tree(state)))


@pytest.mark.unit
def test_replay_files_write_only_new_slots_and_restore_the_buffer(tmp_path):
    # A uniform ring of 10 slots fed 4 transitions at a time (num_envs = 4 ... the
    # counts are by hand): saves after 4, 8, 16 and 28 writes.
    agent = dqn.DQN(qlearn.DQNConfig(batch_size=2), 2)
    replay = host_replay.UniformReplay(agent, 4)
    buffer = replay.init(np.zeros(3, np.float32), 10, 4)
    files = ReplayFiles(replay.ring_shape(buffer))
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    writes, rng, sizes = np.zeros(1, np.int64), np.random.default_rng(0), []
    for step, new in ((4, 4), (8, 4), (16, 8), (28, 12)):
        for _ in range(new // 4):
            window = {"obs": rng.random((1, 4, 3), np.float32),
                      "action": rng.integers(0, 2, (1, 4)).astype(np.int32),
                      "reward": rng.random((1, 4), np.float32),
                      "terminated": rng.random((1, 4)) < 0.3,
                      "next_obs": rng.random((1, 4, 3), np.float32),
                      "action_prob": np.ones((1, 4), np.float32),
                      "last": rng.random((1, 4)) < 0.3, "valid": np.ones((1, 4), bool)}
            buffer = replay.add_window(buffer, window, 0.9)
            writes = writes + replay.slot_writes(window)
        before = files.bytes_written
        tree = files.save(folder, step, buffer, writes, keep=2)
        (folder / f"step_{step:012d}.ckpt").write_bytes(b"")  # as the driver does,
        for old in sorted(folder.glob("step_*.ckpt"))[:-2]:  # keeping the newest 2
            old.unlink()
        sizes.append(files.bytes_written - before)
        restored = ReplayFiles(replay.ring_shape(buffer)).restore(
            folder, step, tree, jax.eval_shape(lambda: buffer), writes)
        _assert_trees_equal(restored, buffer)
    names = sorted(p.name for p in (folder / "replay").glob("*.npz"))
    # 4 new slots: full (4 filled); 4: delta (4 + 4 < 10); 8: full (the deltas would
    # reach 10); 12 (more than the ring): full of the 10 filled slots.
    assert names == ["full_000000000016.npz", "full_000000000028.npz"]
    assert sizes[1] < sizes[0] * 1.5 and sizes[3] > sizes[1]


def _run_to(trainer, stop_step, folder):
    """Run ``trainer`` from scratch, checkpointing into ``folder`` after every chunk, and
    stop after the chunk that reaches ``stop_step``; returns (the state's snapshot, the
    checkpoint file, the metrics)."""
    seen = {}

    class Stop(Exception):
        pass

    def on_chunk(state, metrics):
        tree = trainer.checkpoint_tree(state, folder)
        path = folder / f"step_{state.step:012d}.ckpt"
        checkpoint.save(path, tree, {"kind": "run"})
        seen["history"] = seen.get("history", []) + [metrics]
        if state.step >= stop_step:
            seen["snapshot"], seen["path"] = _snapshot(trainer, state), path
            raise Stop

    with pytest.raises(Stop):
        trainer.run(on_chunk)
    return seen["snapshot"], seen["path"], seen["history"]


@pytest.mark.edge
def test_host_checkpoint_restores_the_state_exactly_and_the_cut_marks_the_newest_rows(
        tmp_path):
    agent, train = qlearn.api.make_configs(**CARTPOLE)
    trainer = select.make_trainer(agent, train)
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    try:
        saved, path, _ = _run_to(trainer, 1024, folder)
    finally:
        trainer.close()
    # A fresh trainer (a new process would build one) restores it bit for bit.
    fresh = select.make_trainer(agent, train)
    try:
        tree, _ = checkpoint.load(path, fresh.state_template(folder))
        state = fresh.restore_state(tree, folder)
        assert state.restored and state.step == 1024 and int(state.buffer.size) == 800
        _assert_trees_equal(host_state.to_tree(state), saved)
        # Python numbers stay Python numbers (the host loop adds to them every step).
        assert isinstance(state.book.finished_count, int)
        # On resume the envs are reset and the newest row of every env is cut: marked
        # last (its discount kept: it bootstraps); nothing else in replay changes.
        fresh.resume_envs(state)
        after = jax.device_get(host_state.to_tree(state))
        newest = (int(saved["buffer"]["position"]) - 1 - np.arange(4)) % 800
        last = np.asarray(saved["buffer"]["storage"]["last"]).copy()
        last[newest] = True
        np.testing.assert_array_equal(after["buffer"]["storage"]["last"], last)
        _assert_trees_equal(after["buffer"], saved["buffer"], skip={"['storage']['last']"})
        _assert_trees_equal(after["agent"], saved["agent"])
        np.testing.assert_array_equal(after["key"], saved["key"])
        assert not np.array_equal(after["obs"], saved["obs"])  # reset observations
        assert after["first"].all() and not after["episode_return"].any()
    finally:
        fresh.close()


@pytest.mark.edge
@pytest.mark.slow
def test_interrupted_host_run_resumes_to_the_end_with_one_row_per_evaluation(tmp_path):
    import os
    import signal

    from qlearn.errors import TrainingInterrupted

    whole = qlearn.train(out=tmp_path / "whole", **CARTPOLE)

    def interrupt(rows):
        if rows[0]["step"] >= 1024:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(TrainingInterrupted):
        qlearn.train(out=tmp_path / "cut", on_chunk=interrupt, **CARTPOLE)
    # Up to the interruption the two runs are the same run: same checkpoint.
    agent, train = qlearn.api.make_configs(**CARTPOLE)
    trainer = select.make_trainer(agent, train)
    try:
        at_cut = [load_state(trainer, tmp_path / name / "checkpoints" / "step_000000001024.ckpt",
                             "")[0] for name in ("whole", "cut")]
    finally:
        trainer.close()
    _assert_trees_equal(*(host_state.to_tree(s) for s in at_cut))
    shutil.copytree(tmp_path / "cut", tmp_path / "cut_again")
    resumed = qlearn.resume(tmp_path / "cut")
    steps = [row["step"] for row in resumed.metrics]
    assert steps == [row["step"] for row in whole.metrics] == [512, 1024, 1536]
    # Rows before the cut are the ones written before it, unchanged.
    np.testing.assert_equal(_rows(resumed.metrics[:2]), _rows(whole.metrics[:2]))
    rows = (tmp_path / "cut" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3
    # The envs restart from a seed of (run seed, step): resuming is itself deterministic.
    again = qlearn.resume(tmp_path / "cut_again")
    _assert_trees_equal(again.params, resumed.params)
    np.testing.assert_equal(_rows(again.metrics), _rows(resumed.metrics))
    # The replay lives beside the checkpoints, and only the files kept ones need.
    replay = sorted(p.name for p in (tmp_path / "cut" / "checkpoints" / "replay").glob("*"))
    assert "index.json" in replay and any(name.startswith("full_") for name in replay)


def _pattern():
    # test_frame_replay's frames naming (t, episode, tag); both episode ends occur (the
    # time limit truncates at 6 steps)
    return FrameStackObservation(TimeLimit(PatternEnv(termination_probability=0.1), 6), 4,
                                 padding_type="reset")


def _frame_trainer(**agent_options):
    agent = qlearn.DQNConfig(**{**dict(buffer_size=48, batch_size=4, learning_starts=10**6,
                                       train_period=2, gamma=0.9, n_step=3),
                                **agent_options})
    train = qlearn.TrainConfig(env="Pattern", loop="host", num_envs=2, total_steps=120,
                               eval_period=40, checkpoint_period=20, num_eval_episodes=1,
                               num_heldout_states=4)
    return host.make_trainer(agent, train, env=_pattern, replay="frames")


@pytest.mark.edge
def test_frame_replay_restores_exactly_and_no_window_crosses_the_resume_cut(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    trainer = _frame_trainer()
    try:
        saved, path, _ = _run_to(trainer, 60, folder)  # 3 checkpoints: full, deltas
    finally:
        trainer.close()
    fresh = _frame_trainer()
    try:
        tree, _ = checkpoint.load(path, fresh.state_template(folder))
        state = fresh.restore_state(tree, folder)
        _assert_trees_equal(host_state.to_tree(state), saved)
        before = jax.device_get(state.buffer)
        fresh.resume_envs(state)
        buffer = jax.device_get(state.buffer)
        # Every env whose newest slot started a transition got the extra slot holding
        # the newest frame of its observation, and that transition is now last.
        for env in range(2):
            newest = (int(before.position[env]) - 1) % before.num_slots
            if before.starts[env, newest]:
                slot = int(before.position[env]) % before.num_slots
                np.testing.assert_array_equal(buffer.frames[env, slot], saved["obs"][env, -1])
                assert buffer.last[env, newest] and not buffer.starts[env, slot]
                assert buffer.discount[env, newest] == before.discount[env, newest]
        # Run on past the cut, then sample n-step windows: a window continues only inside
        # one episode (the frames name it), and every transition's next frame is the
        # same episode one step on: none joins the cut episode to the new one.
        plans = fresh.chunk_plans(state.step)
        for plan in plans[:1]:  # the cut slots are still in the 24-slot rings
            state, _ = fresh.run_chunk(state, fresh.hyperparams, plan)
        transitions, continues = jax.jit(frames.sample, static_argnums=(2, 3, 4))(
            state.buffer, jax.random.PRNGKey(1), 2_000, 4, 3)
        obs = np.asarray(transitions["obs"])[:, :, -1, 0]  # (t, episode, tag) rows
        next_obs = np.asarray(transitions["next_obs"])[:, :, -1, 0]
        # The steps a target uses: the first, and those reached through continues.
        used = np.concatenate([np.ones((2_000, 1), bool),
                               np.cumprod(np.asarray(continues)[:, :-1], axis=1) > 0], axis=1)
        np.testing.assert_array_equal(next_obs[used][:, 1:], obs[used][:, 1:])
        np.testing.assert_array_equal(next_obs[used][:, 0], obs[used][:, 0] + 1)
        link = np.asarray(continues)[:, :-1] & used[:, :-1]
        np.testing.assert_array_equal(obs[:, 1:][link], next_obs[:, :-1][link])
        assert link.any() and (~used).any()
    finally:
        fresh.close()


@pytest.mark.filterwarnings("ignore:learning_starts")  # replay only, by design
@pytest.mark.edge
def test_frame_run_driven_resumes_to_the_end(tmp_path):
    # The run folder path through the driver (incremental frame replay files).
    trainer = _frame_trainer()

    def stop(rows):
        raise KeyboardInterrupt

    try:
        with pytest.raises(KeyboardInterrupt):
            drive(trainer, tmp_path / "run", on_chunk=stop, tensorboard=False)
    finally:
        trainer.close()
    fresh = _frame_trainer()
    try:
        path = sorted((tmp_path / "run" / "checkpoints").glob("step_*.ckpt"))[-1]
        state, header = load_state(fresh, path, "")
        result = drive(fresh, tmp_path / "run", state=state, rows=header["rows"],
                       tensorboard=False)
    finally:
        fresh.close()
    assert [row["step"] for row in result.metrics] == [40, 80, 120]


@pytest.mark.filterwarnings("ignore:learning_starts")  # replay only, by design
@pytest.mark.edge
def test_checkpoint_bytes_without_a_folder_hold_the_whole_replay(tmp_path):
    # A sweep trial streams its checkpoints as bytes (no run folder): the replay is in
    # the file itself, and the bytes restore the state exactly.
    trainer = _frame_trainer()
    sent = []
    try:
        drive(trainer, None, tensorboard=False,
              checkpoint_sink=lambda step, data: sent.append((step, data)))
    finally:
        trainer.close()
    step, data = sent[1]
    assert step == 40 and not (tmp_path / "replay").exists()
    fresh = _frame_trainer()
    try:
        state, header = load_state(fresh, "checkpoint", "", data)
        assert state.step == 40 and header["step"] == 40
        assert int(np.asarray(state.buffer.size).sum()) > 0
        tree, _ = checkpoint.load("checkpoint", fresh.state_template(), data)
        _assert_trees_equal(host_state.to_tree(state), tree)
    finally:
        fresh.close()


def _tree_is_consistent(tree) -> bool:
    """Every inner node of a sum tree (numpy levels) is the sum of its two children."""
    levels = [np.asarray(level) for level in tree.levels]
    return all(np.allclose(levels[l], levels[l + 1][0::2] + levels[l + 1][1::2])
               for l in range(len(levels) - 1))


@pytest.mark.edge
@pytest.mark.parametrize("kind", ["uniform", "frames"])
def test_prioritised_replay_resumes_exactly_with_its_priorities_kept_whole(tmp_path, kind):
    # Priorities change anywhere in the buffer (each gradient step rewrites its batch's),
    # so the sum tree is kept whole in every checkpoint while the slots go to the
    # incremental replay files; a run checkpointed at full and delta files restores its
    # tree, maximum and counts exactly, and the resume cut keeps the tree consistent.
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    if kind == "uniform":
        agent, train = qlearn.api.make_configs(**CARTPOLE, prioritized_replay=True, n_step=2)
        make = lambda: select.make_trainer(agent, train)
        stop_at = 1024
    else:
        make = lambda: _frame_trainer(prioritized_replay=True, learning_starts=20)
        stop_at = 60
    trainer = make()
    try:
        saved, path, _ = _run_to(trainer, stop_at, folder)
    finally:
        trainer.close()
    assert any(p.name.startswith("delta") for p in (folder / "replay").glob("*.npz"))
    leaves = np.asarray(saved["buffer"]["tree"]["levels"][str(len(
        saved["buffer"]["tree"]["levels"]) - 1)])
    assert len(np.unique(leaves[leaves > 0])) > 2  # learnt priorities, not only the max
    fresh = make()
    try:
        tree, _ = checkpoint.load(path, fresh.state_template(folder))
        state = fresh.restore_state(tree, folder)
        _assert_trees_equal(host_state.to_tree(state), saved)
        fresh.resume_envs(state)
        buffer = jax.device_get(state.buffer)
        assert _tree_is_consistent(buffer.tree)
        if kind == "frames":  # an opened transition is sampleable, its extra slot not
            before = jax.device_get(fresh.restore_state(tree, folder).buffer)
            slots = before.frames.num_slots
            for env in range(2):
                newest = (int(before.frames.position[env]) - 1) % slots
                if before.frames.starts[env, newest]:
                    extra = int(before.frames.position[env]) % slots
                    leaves = buffer.tree.levels[-1]
                    assert leaves[env * slots + newest] == buffer.max_priority
                    assert leaves[env * slots + extra] == 0
        plans = fresh.chunk_plans(state.step)
        state, _ = fresh.run_chunk(state, fresh.hyperparams, plans[0])  # it runs on
        assert _tree_is_consistent(jax.device_get(state.buffer).tree)
    finally:
        fresh.close()
