"""Sweeps: spec expansion by hand, one-line errors for bad specs, the Ray backend giving
the same per-seed results as the local one (a killed worker included), resuming a sweep,
and the one-line error when Ray is not installed."""

import json
import shutil
import socket
import sys

import numpy as np
import pytest

from qlearn import api
from qlearn.cli import main
from qlearn.experiment import sweep as sweeps
from qlearn.experiment.run_folder import read_metrics
from sweep_checks import per_seed, refuses_in_one_line, same_rows

# Short CartPole runs: 3 evaluations and 3 checkpoints per trial, 2 vmapped seeds.
BASE = dict(total_steps=3000, eval_period=1000, checkpoint_period=1000, num_eval_episodes=2,
            learning_starts=256, buffer_size=2000, batch_size=32, num_heldout_states=32,
            epsilon_decay_steps=2000)
SPEC = {"env": "CartPole-v1", "seeds": 2, "base": BASE,
        "space": {"learning_rate": [1e-2, 3e-3], "gamma": [0.99, 0.9]}}


@pytest.mark.unit
def test_grid_is_the_cartesian_product_in_order():
    spec = sweeps.parse_spec({"space": {"learning_rate": [0.01, 0.001],
                                        "double_q": [True, False],
                                        "hidden_sizes": [[64, 64]]},
                              "base": {"total_steps": 5000}})
    trials = sweeps.expand(spec)
    assert [t.overrides for t in trials] == [
        {"learning_rate": 0.01, "double_q": True, "hidden_sizes": (64, 64)},
        {"learning_rate": 0.01, "double_q": False, "hidden_sizes": (64, 64)},
        {"learning_rate": 0.001, "double_q": True, "hidden_sizes": (64, 64)},
        {"learning_rate": 0.001, "double_q": False, "hidden_sizes": (64, 64)}]
    assert trials[1].label == "learning_rate=0.01, double_q=false, hidden_sizes=64,64"
    assert trials[1].folder == "001-learning_rate=0.01-double_q=false-hidden_sizes=64_64"
    assert sweeps.options(spec, trials[3]) == {
        "total_steps": 5000, "learning_rate": 0.001, "double_q": False,
        "hidden_sizes": (64, 64), "env": "CartPole-v1", "num_seeds": 1}


@pytest.mark.unit
def test_the_example_spec_is_valid_and_has_four_trials():
    from pathlib import Path

    spec = sweeps.load_spec(Path(__file__).parents[1] / "examples" / "sweep_cartpole.yaml")
    trials = sweeps.expand(spec)
    assert len(trials) == 4 and spec.seeds == 2 and spec.env == "CartPole-v1"
    for trial in trials:
        api.make_configs(None, **sweeps.options(spec, trial))  # raises if invalid


@pytest.mark.edge
def test_yaml_numbers_are_read_as_their_fields_types(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("space:\n  learning_rate: [1e-3, 2]\n  num_envs: [8]\n")
    spec = sweeps.load_spec(path)  # YAML reads 1e-3 as a string, 2 as an int
    assert spec.space == {"learning_rate": [0.001, 2.0], "num_envs": [8]}
    assert all(isinstance(v, float) for v in spec.space["learning_rate"])


@pytest.mark.unit
def test_random_search_draws_num_trials_within_ranges_reproducibly():
    data = {"search": "random", "num_trials": 200, "seed": 3,
            "space": {"learning_rate": {"low": 1e-4, "high": 1e-1, "log": True},
                      "tau": {"low": 0.5, "high": 1.0},
                      "batch_size": {"low": 16, "high": 20},
                      "loss": ["squared", "huber"]}}
    trials = sweeps.expand(sweeps.parse_spec(data))
    assert len(trials) == 200
    lr = np.array([t.overrides["learning_rate"] for t in trials])
    tau = np.array([t.overrides["tau"] for t in trials])
    batch = [t.overrides["batch_size"] for t in trials]
    assert lr.min() >= 1e-4 and lr.max() <= 1e-1 and tau.min() >= 0.5 and tau.max() <= 1.0
    # log-uniform: about half the draws below the geometric midpoint 10^-2.5
    assert 0.35 < np.mean(lr < 10 ** -2.5) < 0.65
    assert 0.35 < np.mean(tau < 0.75) < 0.65
    assert set(batch) == {16, 17, 18, 19, 20} and all(isinstance(b, int) for b in batch)
    assert {t.overrides["loss"] for t in trials} == {"squared", "huber"}
    assert len({t.label for t in trials}) == 200 and len({t.folder for t in trials}) == 200
    again = sweeps.expand(sweeps.parse_spec(data))
    other = sweeps.expand(sweeps.parse_spec({**data, "seed": 4}))
    assert [t.overrides for t in again] == [t.overrides for t in trials]
    assert [t.overrides for t in other] != [t.overrides for t in trials]


BAD_SPECS = [
    ({"space": {"learning_rat": [0.1]}}, "space.learning_rat=None: unknown config field of dqn"),
    ({"space": {"learning_rate": []}}, "space.learning_rate=[]: must list at least one value"),
    ({"space": {"learning_rate": 0.1}}, "space.learning_rate=0.1: must be a list of values"),
    ({"search": "bayes", "space": {"tau": [1.0]}}, "search='bayes': allowed: grid, random"),
    ({"search": "random", "space": {"tau": [1.0]}},
     "num_trials=None: required by search: random"),
    ({"search": "random", "num_trials": 0, "space": {"tau": [1.0]}},
     "num_trials=0: must be an integer >= 1"),
    ({"num_trials": 4, "space": {"tau": [1.0]}}, "num_trials=4: only for search: random"),
    ({"space": {"tau": {"low": 0.1, "high": 1.0}}},
     "a range is only for search: random"),
    ({"search": "random", "num_trials": 2, "space": {"tau": {"low": 1.0, "high": 0.1}}},
     "needs finite low <= high"),
    ({"search": "random", "num_trials": 2,
      "space": {"learning_rate": {"low": 0.0, "high": 0.1, "log": True}}},
     "space.learning_rate.low=0.0: must be > 0 with log: true"),
    ({"space": {"learning_rate": [0.01, -1.0]}},
     "space.learning_rate=-1.0: must be a finite number > 0"),
    ({"base": {"gamma": 1.5}, "space": {"tau": [1.0]}}, "base.gamma=1.5: must be in [0, 1]"),
    ({"space": {"batch_size": [32.5]}}, "space.batch_size=32.5: must be an integer"),
    ({"space": {"tau": [1.0]}, "base": {"tau": 0.5}}, "space.tau=[1.0]: is also in base"),
    ({"space": {"num_seeds": [2]}}, "space.num_seeds=None: set by the spec's own key (seeds)"),
    ({"seeds": 0, "space": {"tau": [1.0]}}, "seeds=0: must be an integer >= 1"),
    ({"space": {"tau": [1.0]}, "resoures": {}}, "resoures={}: unknown key; allowed: env,"),
    ({"env": "NoSuchEnv-v0", "space": {"tau": [1.0]}}, "env='NoSuchEnv-v0': unknown environment"),
    ({"space": {"tau": [1.0]}, "resources": {"num_cpus": -1}},
     "resources.num_cpus=-1: must be a number >= 0"),
]


@pytest.mark.parametrize("data,message", BAD_SPECS, ids=[m[:40] for _, m in BAD_SPECS])
@pytest.mark.edge
def test_bad_spec_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, data, message):
    refuses_in_one_line(tmp_path, capsys, data, message)


@pytest.mark.edge
def test_bad_yaml_and_another_sweeps_folder_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("space: [unclosed\n")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.yaml: spec=" in capsys.readouterr().err
    first = tmp_path / "a.json"
    first.write_text(json.dumps({"space": {"tau": [1.0]}, "base": BASE}))
    spec = sweeps.load_spec(first)
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "sweep.json").write_text(
        json.dumps(sweeps.record(spec, sweeps.expand(spec))))
    second = tmp_path / "b.json"
    second.write_text(json.dumps({"space": {"tau": [0.5]}, "base": BASE}))
    assert main(["sweep", str(second), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds another sweep" in err[0]


@pytest.mark.edge
def test_without_ray_the_ray_backend_is_a_one_line_install_hint(tmp_path, capsys,
                                                                monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(SPEC))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--backend", "ray", "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["qlearn: error: --backend='ray': needs Ray; install it with "
                     "pip install 'qlearn[ray]'"]
    assert not out.exists()


@pytest.mark.edge
def test_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path, capsys):
    pytest.importorskip("ray")
    with socket.socket() as free:  # a port nothing listens on
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(SPEC))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--backend", "ray", "--ray-address",
                 f"127.0.0.1:{port}", "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"qlearn: error: --ray-address='127.0.0.1:{port}': no Ray cluster answers there")
    assert not out.exists()
    assert main(["sweep", str(path), "--ray-address", "auto", "--out", str(out)]) == 2
    assert "--ray-address='auto': needs --backend ray" in capsys.readouterr().err


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "sweep"
    result = api.sweep(SPEC, out, tensorboard=False)
    assert not result.failed and len(result.runs) == 4
    return result


@pytest.mark.edge
def test_local_sweep_writes_the_table_figures_and_run_folders(local_sweep):
    out = local_sweep.out
    for name in ("sweep.json", "table.csv", "table.md", "learning_curves.png",
                 "return_and_q.png"):
        assert (out / name).exists(), name
    assert len(local_sweep.table) == 4
    assert local_sweep.table[0]["configuration"] == "learning_rate=0.01, gamma=0.99"
    assert local_sweep.starts == {label: [0] for label in local_sweep.runs}
    for entry in local_sweep.table:
        folder = out / entry["folder"]
        rows = read_metrics(folder)
        assert len(rows) == 2 * 3  # 2 seeds x 3 evaluations
        final = [r["eval_return_mean"] for r in rows if r["step"] == rows[-1]["step"]]
        assert entry["final_return_low"] <= entry["final_return_iqm"] <= entry["final_return_high"]
        assert min(final) <= entry["final_return_iqm"] <= max(final)
        assert (folder / "checkpoints" / "final.msgpack").exists()
    # the seeds of a trial differ, and so do trials
    rows = local_sweep.runs["learning_rate=0.01, gamma=0.99"]
    assert per_seed([r for r in rows if r["seed"] == 0]) != \
        per_seed([dict(r, seed=0) for r in rows if r["seed"] == 1])


@pytest.mark.slow
@pytest.mark.edge
def test_ray_sweep_gives_the_same_per_seed_results_as_local(local_sweep, ray_instance,
                                                            tmp_path):
    result = api.sweep(SPEC, tmp_path / "sweep", backend="ray", tensorboard=False)
    assert not result.failed and set(result.runs) == set(local_sweep.runs)
    for label, rows in local_sweep.runs.items():
        same_rows(rows, result.runs[label])
        # the driver wrote the folders: metrics and final parameters bit for bit
        folder = next(e["folder"] for e in result.table if e["configuration"] == label)
        same_rows(read_metrics(local_sweep.out / folder), read_metrics(result.out / folder))
        for name in ("final.msgpack", "best.msgpack"):
            assert (local_sweep.out / folder / "checkpoints" / name).read_bytes() == \
                (result.out / folder / "checkpoints" / name).read_bytes()
    assert (tmp_path / "sweep" / "table.csv").read_text() == \
        (local_sweep.out / "table.csv").read_text()


@pytest.mark.slow
@pytest.mark.edge
def test_killed_ray_worker_is_retried_from_its_last_checkpoint(local_sweep, ray_instance,
                                                               tmp_path):
    spec = {**SPEC, "space": {"learning_rate": [1e-2], "gamma": [0.99]}}
    trial = sweeps.expand(sweeps.parse_spec(spec))[0]
    result = api.sweep(spec, tmp_path / "sweep", backend="ray", tensorboard=False,
                       _crash_once=[trial.folder])
    assert not result.failed
    # it started twice: from scratch, then (after its worker exited) from the checkpoint
    # of the first evaluation, not from the start
    first_step = int(local_sweep.runs[trial.label][0]["step"])
    assert result.starts == {trial.label: [0, first_step]}
    same_rows(local_sweep.runs[trial.label], result.runs[trial.label])
    assert (local_sweep.out / "runs" / trial.folder / "checkpoints" / "final.msgpack"
            ).read_bytes() == (result.out / "runs" / trial.folder / "checkpoints" /
                               "final.msgpack").read_bytes()


@pytest.mark.edge
def test_cli_sweep_prints_the_table_and_exits_0(local_sweep, tmp_path, capsys):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({**SPEC, "space": {"learning_rate": [1e-2], "gamma": [0.99]}}))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| learning_rate=0.01, gamma=0.99 | 2 |" in printed
    assert "1 of 1 trials done" in printed
    same_rows(local_sweep.runs["learning_rate=0.01, gamma=0.99"],
               read_metrics(out / "runs" / "000-learning_rate=0.01-gamma=0.99"))


@pytest.mark.edge
def test_rerun_skips_finished_trials_and_resumes_interrupted_ones(local_sweep, tmp_path):
    out = tmp_path / "sweep"
    shutil.copytree(local_sweep.out, out)
    trials = sweeps.expand(sweeps.parse_spec(SPEC))
    finished = out / "runs" / trials[0].folder
    before = (finished / "metrics.csv").stat().st_mtime_ns
    # trial 1 interrupted after its first checkpoint; trial 2 never started
    interrupted = out / "runs" / trials[1].folder / "checkpoints"
    for name in ("final.msgpack", "best.msgpack"):
        (interrupted / name).unlink()
    kept = sorted(interrupted.glob("step_*.ckpt"))
    for path in kept[1:]:
        path.unlink()
    shutil.rmtree(out / "runs" / trials[2].folder)
    # resources and retries do not change results: a re-run may change them
    result = api.sweep({**SPEC, "resources": {"num_cpus": 2}, "max_retries": 1}, out,
                       tensorboard=False)
    first_step = int(local_sweep.runs[trials[1].label][0]["step"])
    assert result.starts == {trials[1].label: [first_step], trials[2].label: [0]}
    assert (finished / "metrics.csv").stat().st_mtime_ns == before
    for label, rows in local_sweep.runs.items():
        same_rows(rows, result.runs[label])
    assert (out / "table.csv").read_text() == (local_sweep.out / "table.csv").read_text()
