"""The vmap backend of sweeps (``qlearn.experiment.sweep_vmap``): a trial's course does
not depend on the other trials of its program, the per-trial folders are ordinary run
folders (load, evaluate, resume, the table), an interrupted vmapped sweep resumes
exactly, trials are grouped by their static fields and split to fit in memory, and bad
specs are one-line errors before anything compiles."""

import json
import os
import shutil
import signal

import pytest

from qlearn import api
from qlearn.cli import main
from qlearn.errors import ConfigError, ResourceError, TrainingInterrupted
from qlearn.experiment import driver, sweep as sweeps, sweep_vmap
from qlearn.experiment.configs import make_configs
from qlearn.agents.registry import config_class
from sweep_checks import per_seed, refuses_in_one_line, same_rows

# Short CartPole runs: 2 evaluations and 2 checkpoints per trial, 2 vmapped seeds.
BASE = dict(total_steps=2000, eval_period=1000, checkpoint_period=1000, num_eval_episodes=2,
            learning_starts=256, buffer_size=1000, batch_size=32, num_heldout_states=32,
            epsilon_decay_steps=1500)
SPEC = {"env": "CartPole-v1", "seeds": 2, "base": BASE, "backend": "vmap",
        "space": {"learning_rate": [1e-2, 3e-3]}}
# the same trial beside another learning rate, and in the other place of the program (a
# float read from the first trial's config instead of the traced values would show)
OTHER = {**SPEC, "space": {"learning_rate": [1e-4, 1e-2]}}


@pytest.fixture(scope="module")
def vmap_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("vmap") / "sweep"
    lines = []
    result = api.sweep(SPEC, out, tensorboard=False, announce=lines.append)
    assert not result.failed and len(result.runs) == 2
    assert lines == ["vmap backend: 2 trial(s) x 2 seed(s) in 1 compiled program(s) "
                     "(trials per program: 2)"]
    return result


@pytest.mark.edge
def test_a_trials_course_does_not_depend_on_the_other_trials_values(vmap_sweep, tmp_path):
    # Exact equality: seed s of a trial computes from its own state, key and
    # hyperparams only, in a program of the same width, so nothing else enters its
    # floating-point operations.
    other = api.sweep(OTHER, tmp_path / "sweep", tensorboard=False)
    label = "learning_rate=0.01"
    same_rows(vmap_sweep.runs[label], other.runs[label])
    mine = sweeps.expand(sweeps.parse_spec(SPEC))[0].folder
    theirs = sweeps.expand(sweeps.parse_spec(OTHER))[1].folder
    assert mine != theirs  # a trial's folder is named by its place in its own sweep
    for name in ("final.msgpack", "best.msgpack"):
        assert (vmap_sweep.out / "runs" / mine / "checkpoints" / name).read_bytes() == \
            (other.out / "runs" / theirs / "checkpoints" / name).read_bytes()
    # and the trials do differ (their learning rates are used)
    assert per_seed(vmap_sweep.runs["learning_rate=0.003"]) != \
        per_seed(other.runs["learning_rate=0.0001"])
    # the seeds of a trial differ too
    rows = vmap_sweep.runs[label]
    assert per_seed([r for r in rows if r["seed"] == 0]) != \
        per_seed([dict(r, seed=0) for r in rows if r["seed"] == 1])


@pytest.mark.edge
def test_trial_folders_are_run_folders_and_the_table_is_written(vmap_sweep, capsys):
    out = vmap_sweep.out
    for name in ("sweep.json", "table.csv", "table.md", "learning_curves.png",
                 "return_and_q.png"):
        assert (out / name).exists(), name
    assert not (out / sweep_vmap.GROUPS_FOLDER).exists()  # the group run, split, removed
    assert [e["configuration"] for e in vmap_sweep.table] == ["learning_rate=0.01",
                                                              "learning_rate=0.003"]
    for entry in vmap_sweep.table:
        folder = out / entry["folder"]
        result = api.load(folder)
        assert result.train_config.num_seeds == 2
        assert result.agent_config.learning_rate == float(entry["configuration"].split("=")[1])
        assert len(result.metrics) == 2 * 2 and {r["seed"] for r in result.metrics} == {0, 1}
        returns = api.evaluate(folder, episodes=2)
        assert returns.shape == (2, 2)
        assert main(["evaluate", str(folder), "--episodes", "1"]) == 0
        # a finished run: resume has nothing to train and keeps its metrics
        resumed = api.resume(folder)
        same_rows(result.metrics, resumed.metrics)
    capsys.readouterr()


@pytest.mark.edge
def test_interrupted_vmap_sweep_resumes_exactly(vmap_sweep, tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    write = driver.write_run_checkpoint
    sent = []

    def write_then_interrupt(*args, **kwargs):
        path = write(*args, **kwargs)
        if not sent:  # SIGINT after the group's first checkpoint
            sent.append(path)
            os.kill(os.getpid(), signal.SIGINT)
        return path

    monkeypatch.setattr(driver, "write_run_checkpoint", write_then_interrupt)
    with pytest.raises(TrainingInterrupted):
        api.sweep(SPEC, out, tensorboard=False)
    monkeypatch.setattr(driver, "write_run_checkpoint", write)
    assert sent and sent[0].parent.parent.parent.name == sweep_vmap.GROUPS_FOLDER
    assert not (out / "table.csv").exists()
    result = api.sweep(SPEC, out, tensorboard=False)
    assert not result.failed
    first_step = int(vmap_sweep.runs["learning_rate=0.01"][0]["step"])  # first checkpoint
    assert result.starts == {label: [first_step] for label in vmap_sweep.runs}
    for entry in vmap_sweep.table:
        label = entry["configuration"]
        same_rows(vmap_sweep.runs[label], result.runs[label])
        for name in ("final.msgpack", "best.msgpack"):
            assert (vmap_sweep.out / entry["folder"] / "checkpoints" / name).read_bytes() \
                == (out / entry["folder"] / "checkpoints" / name).read_bytes()
    assert (out / "table.csv").read_text() == (vmap_sweep.out / "table.csv").read_text()
    # a finished vmapped sweep run again trains nothing
    again = api.sweep(SPEC, out, tensorboard=False)
    assert again.starts == {} and set(again.runs) == set(result.runs)


@pytest.mark.edge
def test_a_diverging_trial_fails_alone_and_its_group_trains_on(vmap_sweep, tmp_path):
    spec = {**SPEC, "base": {**BASE, "max_grad_norm": float("inf")},
            "space": {"learning_rate": [1e30, 1e-2]}}
    result = api.sweep(spec, tmp_path / "sweep", tensorboard=False)
    assert list(result.failed) == ["learning_rate=1e+30"]
    assert "training diverged" in result.failed["learning_rate=1e+30"]
    assert "now 1e+30" in result.failed["learning_rate=1e+30"]
    assert [e["configuration"] for e in result.table] == ["learning_rate=0.01"]
    assert not (tmp_path / "sweep" / sweep_vmap.GROUPS_FOLDER).exists()


@pytest.mark.edge
def test_cli_backend_vmap_says_how_many_programs_and_prints_the_table(tmp_path, capsys):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({k: v for k, v in SPEC.items() if k != "backend"}
                               | {"space": {"learning_rate": [1e-2]}}))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--backend", "vmap", "--out", str(out),
                 "--no-progress"]) == 0
    printed = capsys.readouterr()
    assert "qlearn: vmap backend: 1 trial(s) x 2 seed(s) in 1 compiled program(s)" in \
        printed.err
    assert "| learning_rate=0.01 | 2 |" in printed.out and "1 of 1 trials done" in printed.out
    assert api.load(out / "runs" / "000-learning_rate=0.01").train_config.num_seeds == 2


@pytest.mark.edge
def test_rerun_groups_new_trials_and_resumes_a_trial_with_its_own_checkpoint(vmap_sweep,
                                                                            tmp_path):
    out = tmp_path / "sweep"
    shutil.copytree(vmap_sweep.out, out)
    first, second = sweeps.expand(sweeps.parse_spec(SPEC))
    shutil.rmtree(out / "runs" / first.folder)  # never started
    for name in ("final.msgpack", "best.msgpack"):  # its final checkpoint kept
        (out / "runs" / second.folder / "checkpoints" / name).unlink()
    lines = []
    result = api.sweep(SPEC, out, tensorboard=False, announce=lines.append)
    final_step = int(vmap_sweep.runs[second.label][-1]["step"])
    assert result.starts == {first.label: [0], second.label: [final_step]}
    assert lines == ["vmap backend: 1 trial(s) x 2 seed(s) in 1 compiled program(s) "
                     "(trials per program: 1); 1 resumed from their own checkpoints one by one"]
    same_rows(vmap_sweep.runs[second.label], result.runs[second.label])
    assert len(result.runs[first.label]) == 2 * 2 and not result.failed


def _configs(spec_data):
    spec = sweeps.parse_spec(spec_data)
    trials = sweeps.expand(spec)
    configs = {t.label: make_configs(config_class(spec.algo)(), **sweeps.options(spec, t))
               for t in trials}
    return trials, configs


@pytest.mark.unit
def test_trials_are_grouped_by_their_static_fields():
    trials, configs = _configs({**SPEC, "space": {"hidden_sizes": [[32], [64, 64]],
                                                  "learning_rate": [1e-2, 3e-3],
                                                  "gamma": [0.99, 0.9]}})
    groups = sweep_vmap.plan_groups(trials, configs)
    assert [[t.index for t in g] for g in groups] == [[0, 1, 2, 3], [4, 5, 6, 7]]


@pytest.mark.unit
def test_a_group_too_large_for_memory_is_split_or_refused_in_one_line():
    trials, configs = _configs({**SPEC, "space": {"learning_rate": [1e-2, 3e-3, 1e-3]}})
    groups = sweep_vmap.plan_groups(trials, configs)
    (members, trainer), = sweep_vmap.fit_groups(groups, configs)
    assert trainer is not None and trainer.train_config.num_seeds == 6
    per_trial = sum(sweep_vmap.state_bytes(trainer).values()) / 3
    limit = (int(2.5 * per_trial / sweep_vmap.MEMORY_FRACTION), "memory")
    fitted = sweep_vmap.fit_groups(groups, configs, limit)
    assert [[t.index for t in g] for g, _ in fitted] == [[0, 1], [2]]
    with pytest.raises(ResourceError) as error:
        sweep_vmap.fit_groups(groups, configs, (int(per_trial), "memory"))
    assert "\n" not in str(error.value) and "one trial of the vmap sweep" in str(error.value)


BAD = [
    ({**SPEC, "backend": "gpu"}, "backend='gpu': allowed: local, ray, vmap"),
    ({**SPEC, "seeds": 1, "base": {**BASE, "loop": "host"}},
     "backend='vmap': needs every trial on a JAX-native env (loop jax_native); trial "
     "'learning_rate=0.01' runs on the host loop"),
]


@pytest.mark.parametrize("data,message", BAD, ids=["unknown", "host loop"])
@pytest.mark.edge
def test_bad_vmap_spec_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, data, message):
    refuses_in_one_line(tmp_path, capsys, data, message)


@pytest.mark.edge
def test_unknown_backend_argument_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="backend='gpu': allowed: local, ray, vmap"):
        api.sweep(SPEC, tmp_path / "sweep", backend="gpu")
    assert not (tmp_path / "sweep").exists()
