"""``search: optuna``: a seeded TPE search with pruning over the spec's lists and ranges,
its study in the sweep folder (a re-run continues it, an interrupted trial resumes from
its checkpoint), pruned trials marked in the table; bad Optuna specs are one line."""

from __future__ import annotations

import json

import pytest

from qlearn.errors import ConfigError, TrainingInterrupted
from qlearn.experiment import sweep as sweeps, sweep_optuna, sweep_run

pytestmark = pytest.mark.edge

optuna = pytest.importorskip("optuna")

SPEC = {"env": "CartPole-v1", "search": "optuna", "num_trials": 4, "seed": 3,
        "base": {"total_steps": 1200, "eval_period": 300, "learning_starts": 200,
                 "num_envs": 4, "num_eval_episodes": 2, "num_heldout_states": 8,
                 "checkpoint_period": 300, "hidden_sizes": [16]},
        "space": {"learning_rate": {"low": 1e-4, "high": 1e-2, "log": True},
                  "target_update_period": [100, 200]}}


@pytest.mark.unit
@pytest.mark.parametrize("change,message", [
    ({"num_trials": None}, "num_trials=None: required by search: optuna (an integer >= 1)"),
    ({"pruner": "asha"}, "pruner='asha': allowed: median, hyperband, none"),
    ({"objective": "best"}, "objective='best': allowed: final_return, auc_return"),
    ({"search": "grid", "num_trials": None, "pruner": "median",
      "space": {"learning_rate": [0.01]}}, "pruner='median': only for search: optuna")])
def test_bad_optuna_specs_are_one_line(change, message):
    data = {**SPEC, **change}
    data = {k: v for k, v in data.items() if v is not None}
    with pytest.raises(sweeps.SpecError) as refused:
        sweeps.parse_spec(data)
    assert str(refused.value) == message


@pytest.mark.unit
def test_optuna_runs_on_the_local_and_ray_backends_only(tmp_path):
    with pytest.raises(ConfigError, match="search: optuna asks for its trials as others end: "
                                          "backend local or ray"):
        sweep_run.run_sweep(SPEC, tmp_path / "s", backend="vmap")
    assert not (tmp_path / "s").exists()


def test_a_pruned_search_continues_from_its_study(tmp_path, monkeypatch):
    out = tmp_path / "search"
    real = sweep_run.run_trial

    def cut(agent_config, train_config, data, emit, **kwargs):  # SIGINT after a checkpoint
        def emitted(event):
            emit(event)
            if event[0] == "checkpoint" and event[1] >= 600 and data is None:
                raise TrainingInterrupted(2, 600, "checkpoint")
        return real(agent_config, train_config, data, emitted, **kwargs)

    monkeypatch.setattr(sweep_run, "run_trial", cut)
    with pytest.raises(TrainingInterrupted):
        sweep_run.run_sweep(SPEC, out)
    monkeypatch.setattr(sweep_run, "run_trial", real)
    study = optuna.load_study(study_name="qlearn-sweep", storage=f"sqlite:///{out}/study.db")
    assert [t.state.name for t in study.trials] == ["RUNNING"]
    result = sweep_run.run_sweep(SPEC, out)
    study = optuna.load_study(study_name="qlearn-sweep", storage=f"sqlite:///{out}/study.db")
    assert len(study.trials) == 4 and all(t.state.is_finished() for t in study.trials)
    assert len(result.table) + len(result.failed) == 4
    first = json.loads((out / "runs" / result.table[0]["folder"].split("/")[1] /
                        "config.json").read_text())
    assert first["agent"]["learning_rate"] == study.trials[0].params["learning_rate"]
    # the interrupted trial went on from its checkpoint: its rows are those of one run
    steps = [r["step"] for r in result.runs[next(iter(result.runs))] if r["seed"] == 0]
    assert steps == sorted(set(steps)) and steps[-1] >= 600
    marked = [e["configuration"] for e in result.table if e["configuration"].endswith(
        "(pruned)")]
    pruned = [t for t in study.trials if t.state.name == "PRUNED"]
    assert len(marked) == len(pruned)
    # asking again for the same number of trials trains nothing more
    again = sweep_run.run_sweep(SPEC, out)
    assert len(optuna.load_study(study_name="qlearn-sweep",
                                 storage=f"sqlite:///{out}/study.db").trials) == 4
    assert [e["configuration"] for e in again.table] == \
        [e["configuration"] for e in result.table]
    # a larger num_trials goes on with the same study
    more = sweep_run.run_sweep({**SPEC, "num_trials": 5}, out)
    assert len(optuna.load_study(study_name="qlearn-sweep",
                                 storage=f"sqlite:///{out}/study.db").trials) == 5
    assert len(more.table) + len(more.failed) == 5


def test_the_pruner_is_told_the_objective_so_far():
    rows = [{"step": 300, "seed": 0, "eval_return_mean": 10.0},
            {"step": 300, "seed": 1, "eval_return_mean": 20.0},
            {"step": 600, "seed": 0, "eval_return_mean": 30.0},
            {"step": 600, "seed": 1, "eval_return_mean": 50.0}]
    assert sweep_optuna.so_far(rows, "final_return") == 40.0
    assert sweep_optuna.so_far(rows, "auc_return") == 27.5


@pytest.mark.slow
def test_a_trial_on_ray_waits_for_the_verdict_and_stops_where_it_is_told(ray_instance):
    from qlearn.distributed import ray_sweep
    from qlearn.experiment.configs import make_configs
    from qlearn.experiment.driver import run_trial

    agent_config, train_config = make_configs(env="CartPole-v1", **SPEC["base"])
    seen, done = [], {}

    def judge(name, event):  # stop at the second evaluation, whatever the timing
        step = int(event[1][-1]["step"])
        seen.append(step)
        return "told to stop" if len(seen) == 2 else ""

    ray_sweep.run([("t", agent_config, train_config, None)], run_trial,
                  lambda name, event: None, lambda name, outcome: done.update({name: outcome}),
                  judge=judge)
    result = done["t"]
    assert result.stopped_early == "told to stop"
    assert [r["step"] for r in result.metrics] == seen and len(seen) == 2


@pytest.mark.slow
def test_an_optuna_search_on_ray_runs_its_trials_against_one_study(ray_instance, tmp_path):
    out = tmp_path / "search"
    result = sweep_run.run_sweep(SPEC, out, backend="ray", tensorboard=False)
    study = optuna.load_study(study_name="qlearn-sweep", storage=f"sqlite:///{out}/study.db")
    assert len(study.trials) == 4 and all(t.state.is_finished() for t in study.trials)
    assert len(result.table) + len(result.failed) == 4 and not result.failed
    pruned = {t.number for t in study.trials if t.state.name == "PRUNED"}
    marked = [e for e in result.table if e["configuration"].endswith("(pruned)")]
    assert len(marked) == len(pruned)
    for entry in result.table:  # each trial's folder holds its whole run
        rows = json.loads((out / entry["folder"] / "config.json").read_text())
        assert rows["agent"]["hidden_sizes"] == [16]
        assert (out / entry["folder"] / "checkpoints" / "final.msgpack").exists()
    # a larger num_trials goes on with the same study
    more = sweep_run.run_sweep({**SPEC, "num_trials": 5}, out, backend="ray",
                               tensorboard=False)
    assert len(optuna.load_study(study_name="qlearn-sweep",
                                 storage=f"sqlite:///{out}/study.db").trials) == 5
    assert len(more.table) + len(more.failed) == 5
