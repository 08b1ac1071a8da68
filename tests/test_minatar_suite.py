"""benchmarks/minatar_suite.py without training: its result files, the results page and
figures built from hand-made ones, job selection, and the configs its jobs resolve."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import load_benchmark

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def suite():
    return load_benchmark("minatar_suite")


def _rows(finals, steps=(50_000, 100_000)):
    """Metrics rows of a run whose seeds rise linearly to ``finals``."""
    return [{"seed": seed, "step": step, "eval_return_mean": final * (i + 1) / len(steps),
             "wall_s": 10.0 * (i + 1)}
            for i, step in enumerate(steps) for seed, final in enumerate(finals)]


def _write(suite, folder: Path, job: str, preset: str, sticky: float, finals, wall: float,
           steps=(50_000, 100_000), cpus_usable=2, cpu_model=None):
    header = {"kind": "header", "job": job, "commit": "0123456789abcdef", "command": "cmd",
              "machine": {"platform": "Linux", "cpu_count": 2, "cpus_usable": cpus_usable,
                          "jax": "0", "device": "cpu",
                          **({"cpu_model": cpu_model} if cpu_model else {})},
              "wall_s": wall, "final_step": 100_000,
              "settings": {"preset": preset, "num_eval_episodes": 32, "eval_epsilon": 0.0,
                           "repeat_action_probability": sticky}}
    suite.write_result(folder / f"{job}.jsonl", header, _rows(finals, steps))


def test_report_from_hand_made_results(suite, tmp_path):
    _write(suite, tmp_path, "Breakout-MinAtar__dqn", "minatar", 0.1, [1.0, 2.0, 3.0, 100.0],
           1234.0)
    _write(suite, tmp_path, "Breakout-MinAtar__pqn", "pqn-minatar", 0.0, [4.0, 6.0, 8.0],
           56.0, cpus_usable=1, cpu_model="EPYC, cache 1024 KB")  # beside another job
    # a peer row with a final return only: one point per seed
    _write(suite, tmp_path, "Breakout-MinAtar__purejaxql", "pqn_minatar.yaml", 0.0,
           [5.0, 7.0, 9.0], 78.0, steps=(100_000,))
    lines = (tmp_path / "Breakout-MinAtar__dqn.jsonl").read_text().splitlines()
    assert len(lines) == 5  # the header and one line per seed
    assert json.loads(lines[4]) == {"kind": "seed", "seed": 3, "final_return": 100.0,
                                    "curve": [[50_000, 50.0], [100_000, 100.0]]}

    doc, figures = tmp_path / "page" / "minatar.md", tmp_path / "page" / "figures"
    summary = suite.write_report(tmp_path, doc, figures)
    breakout = summary["games"]["Breakout-MinAtar"]
    assert breakout["dqn"]["iqm"] == pytest.approx(2.5)  # 1 and 100 trimmed off
    assert breakout["pqn"]["iqm"] == pytest.approx(6.0)  # fewer than 4 seeds: the mean
    low, high = breakout["dqn"]["interval"]
    assert 1.0 <= low <= 2.5 <= high <= 100.0
    # normalised by DQN's IQM (2.5): dqn [0.4, 0.8, 1.2, 40] -> 1.0, pqn [1.6, 2.4, 3.2]
    assert summary["aggregate"]["dqn"]["iqm"] == pytest.approx(1.0)
    assert summary["aggregate"]["pqn"]["iqm"] == pytest.approx(2.4)
    assert "rainbow" not in summary["aggregate"]
    assert "Breakout-MinAtar__rainbow" in summary["missing"]
    assert len(summary["missing"]) == 5 * (len(suite.ALGOS) + len(suite.PEERS)) - 3
    assert "Freeway-MinAtar__purejaxql" in summary["missing"]
    assert breakout["purejaxql"]["iqm"] == pytest.approx(7.0)

    page = doc.read_text()
    assert "| dqn | minatar | 100,000 | 2.50 | [" in page
    assert "| pqn | pqn-minatar | 100,000 | 6.00 | [" in page
    assert "| 4 | 1,234 | 0.1 | 0.0 | 32 | 0123456 |" in page
    assert "| rainbow | | | not run yet |" in page
    assert "- Breakout-MinAtar__dqn: commit 0123456789ab, Linux, 2 CPUs," in page
    # Young & Tian's DQN at 1M on Breakout (9.2): every hand-made row ends below it
    assert "Published at 1,000,000 env steps: Young & Tian's DQN, 9.2 (" in page
    assert "; rows ending below it: dqn, pqn, purejaxql.\n" in page
    assert "Young & Tian's DQN, 32.7 (" in page  # SpaceInvaders, where nothing ran
    assert page.count("; no row has run yet.") == 4
    assert "- Breakout-MinAtar__pqn: commit 0123456789ab, Linux, EPYC, cache 1024 KB, " \
        "1 of 2 CPUs," in page
    assert "| purejaxql | pqn_minatar.yaml | 100,000 | 7.00 | [" in page
    assert "| pqn | 2.40 | [" in page
    assert "](figures/minatar_Breakout-MinAtar.png)" in page
    png = figures / "minatar_Breakout-MinAtar.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in figures.iterdir()) == [png.name]  # only games with files


def test_a_peers_own_curve_is_drawn_but_its_final_is_the_greedy_evaluation(suite, tmp_path):
    """A peer row with its script's test curve: the table and aggregate take the seeds'
    final_return (the greedy evaluation), never the curve's last point; a game's findings
    file goes under its figure."""
    _write(suite, tmp_path, "Asterix-MinAtar__pqn", "pqn-minatar", 0.0, [4.0, 6.0, 8.0], 5.0)
    header = {"kind": "header", "job": "Asterix-MinAtar__purejaxql", "commit": "fedcba987654",
              "command": "cmd", "machine": {}, "wall_s": 9.0, "final_step": 100_000,
              "curve": "their test during training",
              "settings": {"preset": "pqn_minatar.yaml", "num_eval_episodes": 32,
                           "eval_epsilon": 0.0, "repeat_action_probability": 0.0}}
    seeds = [{"kind": "seed", "seed": i, "final_return": final,
              "curve": [[49_152, 1.0], [98_304, 50.0]]} for i, final in enumerate([2.0, 3.0])]
    (tmp_path / "Asterix-MinAtar__purejaxql.jsonl").write_text(
        "".join(json.dumps(line) + "\n" for line in [header, *seeds]))
    (tmp_path / "findings").mkdir()
    (tmp_path / "findings" / "Asterix-MinAtar.md").write_text("**Why.** A finding.\n")
    doc, figures = tmp_path / "page" / "minatar.md", tmp_path / "page" / "figures"
    summary = suite.write_report(tmp_path, doc, figures)
    assert summary["games"]["Asterix-MinAtar"]["purejaxql"]["iqm"] == pytest.approx(2.5)
    page = doc.read_text()
    assert "| purejaxql | pqn_minatar.yaml | 100,000 | 2.50 | [" in page
    # the game's finding follows its figure, before the next game's section
    asterix = page[page.index("## Asterix-MinAtar"):page.index("## Breakout-MinAtar")]
    assert asterix.index("minatar_Asterix-MinAtar.png") < asterix.index("**Why.** A finding.")
    assert (figures / "minatar_Asterix-MinAtar.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.edge
def test_the_peers_test_curves_come_from_its_wandb_log(tmp_path, monkeypatch):
    """Rows logged as purejaxql's script logs them with WANDB_LOG_ALL_SEEDS (every update,
    each seed's metrics under rng<first word of its key>/, the last test repeated between
    tests): each seed gets the rows of the updates that ran a test, in order."""
    wandb = pytest.importorskip("wandb")
    peer = load_benchmark("pqn_minatar")
    monkeypatch.setenv("WANDB_SILENT", "true")
    config = {"TOTAL_TIMESTEPS": 40 * 64, "NUM_STEPS": 8, "NUM_ENVS": 8, "TEST_INTERVAL": 0.25}
    keys = [17, 4_000_000_000]  # 40 updates, a test every 10
    run = wandb.init(mode="offline", dir=str(tmp_path), project="p")
    for update in range(1, 41):
        tested = update // 10 * 10
        row = {"update_steps": update}
        for seed, key in enumerate(keys):
            row.update({f"rng{key}/update_steps": update, f"rng{key}/env_step": update * 64,
                        f"rng{key}/test/returned_episode_returns": tested + seed / 10})
        run.log(row, step=update)
    run.finish()
    wandb.teardown()  # the process's W&B state back to none, for later tests
    curves = peer.peer_test_curves(str(tmp_path / "wandb"), keys, config)
    assert curves == [[[640 * k, 10.0 * k] for k in (1, 2, 3, 4)],
                      [[640 * k, pytest.approx(10.0 * k + 0.1)] for k in (1, 2, 3, 4)]]


def test_jobs_list_and_refusals(suite, tmp_path, capsys):
    _write(suite, tmp_path, "Freeway-MinAtar__dqn", "minatar", 0.1, [1.0], 1.0)
    (tmp_path / "runs" / "Freeway-MinAtar__pqn").mkdir(parents=True)
    (tmp_path / "runs" / "Freeway-MinAtar__pqn" / "config.json").write_text("{}")
    assert suite.main(["--list", "--results-dir", str(tmp_path)]) == 0
    status = {row["job"]: row["status"] for row in map(json.loads,
                                                       capsys.readouterr().out.splitlines())}
    assert len(status) == 5 * len(suite.ALGOS)
    assert status["Freeway-MinAtar__dqn"] == "done"
    assert status["Freeway-MinAtar__pqn"] == "partial"
    assert status["Asterix-MinAtar__rainbow"] == "missing"
    with pytest.raises(SystemExit, match="unknown job 'Pong__dqn'"):
        suite.split_job("Pong__dqn")
    with pytest.raises(SystemExit):  # a smoke run's settings never land in the real folder
        suite.main(["--total-steps", "20000", "--jobs", "Breakout-MinAtar__dqn"])
    assert "--results-dir of their own" in capsys.readouterr().err


class _FakeJob:
    """A job process that ends at its second poll, Asterix's with status 3."""

    started: list = []

    def __init__(self, argv, env):
        self.argv, self.env, self.returncode, self.polls = argv, env, None, 0
        self.job = argv[argv.index("--run-job") + 1]
        self.cpus = argv[argv.index("--cpus") + 1] if "--cpus" in argv else None
        self.beside = [other.job for other in self.started if other.returncode is None]
        self.started.append(self)

    def poll(self):
        self.polls += 1
        if self.polls >= 2:
            self.returncode = 3 if self.job.startswith("Asterix") else 0
        return self.returncode


def test_workers_run_jobs_at_once_each_on_its_share_of_the_cpus(suite, tmp_path,
                                                                  monkeypatch, capsys):
    monkeypatch.setattr(suite.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(suite.subprocess, "Popen", _FakeJob)
    monkeypatch.setattr(suite.signal, "signal", lambda *args: None)  # pytest keeps its own
    monkeypatch.setattr(suite.time, "sleep", lambda seconds: None)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    _write(suite, tmp_path, "Breakout-MinAtar__dqn", "minatar", 0.1, [1.0], 1.0)
    jobs = ["Breakout-MinAtar__dqn", "Breakout-MinAtar__pqn", "Asterix-MinAtar__pqn",
            "Freeway-MinAtar__pqn"]
    _FakeJob.started = []
    assert suite.run_jobs(jobs, tmp_path, 1000, 1, "cmd", workers=2) == 3
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {"job": "Breakout-MinAtar__dqn", "skipped": "result file exists"} in out
    assert {"job": "Asterix-MinAtar__pqn", "exit_status": 3} in out
    first, second, third = _FakeJob.started
    assert [first.job, second.job, third.job] == jobs[1:]  # in order, the done one skipped
    assert (first.cpus, second.cpus) == ("0,1", "2,3") and second.beside == [first.job]
    assert third.cpus in ("0,1", "2,3") and len(third.beside) <= 1  # a freed share
    assert all("xla_cpu_multi_thread_eigen" not in job.env.get("XLA_FLAGS", "")
               for job in _FakeJob.started)  # two CPUs a job: XLA's threads kept
    _FakeJob.started = []
    assert suite.run_jobs(jobs[1:], tmp_path, 1000, 1, "cmd", workers=4) == 3
    assert sorted(job.cpus for job in _FakeJob.started) == ["0", "1", "2"]
    assert all(job.env["XLA_FLAGS"].split() == ["--xla_cpu_multi_thread_eigen=false"]
               for job in _FakeJob.started)
    _FakeJob.started = []
    assert suite.run_jobs(jobs[2:3], tmp_path, 1000, 1, "cmd") == 3  # one at a time
    assert _FakeJob.started[0].cpus is None  # and unpinned


def test_a_job_pins_itself_to_its_cpus_and_too_many_workers_are_refused(suite, tmp_path,
                                                                         monkeypatch, capsys):
    pinned = []
    monkeypatch.setattr(suite.os, "sched_setaffinity", lambda pid, cpus: pinned.append(cpus))
    monkeypatch.setattr(suite, "run_job", lambda *args: 0)
    assert suite.main(["--run-job", "Breakout-MinAtar__pqn", "--cpus", "2,3",
                       "--results-dir", str(tmp_path)]) == 0
    assert pinned == [[2, 3]]
    monkeypatch.setattr(suite.os, "sched_getaffinity", lambda pid: {0, 1})
    for workers in ("3", "0"):
        with pytest.raises(SystemExit):
            suite.main(["--workers", workers, "--results-dir", str(tmp_path)])
        assert f"--workers {workers}: between 1 and this machine's 2 usable CPUs" in \
            capsys.readouterr().err


def test_the_workers_benchmark_times_the_second_half_and_refuses_what_it_cannot(
        tmp_path, monkeypatch, capsys):
    bench = load_benchmark("minatar_workers")
    import qlearn

    def fake_train(out, **settings):  # seed 0 logs every 1,000 env steps, 200 per second
        rows = [f"{seed},{step},{step / 200}"
                for step in range(1000, settings["total_steps"] + 1, 1000) for seed in (0, 1)]
        out.mkdir()
        (out / "training.csv").write_text("seed,step,wall_s\n" + "\n".join(rows) + "\n")

    monkeypatch.setattr(qlearn, "train", fake_train)
    assert bench.pace("minatar", 12_000, 3, tmp_path / "a") == pytest.approx(200.0)
    with pytest.raises(SystemExit, match="--steps 1000 is too short to time"):
        bench.pace("minatar", 1_000, 3, tmp_path / "b")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    with pytest.raises(SystemExit):
        bench.main(["--workers", "3"])
    assert "--workers 3: between 1 and this machine's 2 usable CPUs" in capsys.readouterr().err


def test_jobs_resolve_their_presets(suite):
    from qlearn.agents.configs import DQNConfig, PQNConfig

    pqn, train = suite.resolve("Breakout-MinAtar", "pqn", 1_000_000, 3)
    assert type(pqn) is PQNConfig
    assert (pqn.network, pqn.norm, pqn.optimizer, pqn.learning_rate, pqn.td_lambda) == \
        ("minatar_cnn", "layer_norm", "radam", 5e-4, 0.65)
    assert (pqn.rollout_steps, pqn.num_epochs, pqn.num_minibatches) == (32, 2, 32)
    assert (pqn.epsilon_end, pqn.epsilon_decay_steps, pqn.reward_scale) == (0.05, 100_000, 1.0)
    assert pqn.learning_rate_decay and pqn.max_grad_norm == 10.0
    assert (train.preset, train.num_envs, train.num_seeds, train.total_steps) == \
        ("pqn-minatar", 128, 3, 1_000_000)
    assert (train.eval_period, train.num_eval_episodes, train.repeat_action_probability) == \
        (50_000, 32, 0.0)
    dqn, train = suite.resolve("Seaquest-MinAtar", "rainbow", 1_000_000, 3)
    assert type(dqn) is DQNConfig and dqn.distributional and dqn.noisy_nets
    assert (train.preset, train.repeat_action_probability, train.eval_epsilon) == \
        ("rainbow-minatar", 0.1, 0.0)
    dqn, train = suite.resolve("Asterix-MinAtar", "dqn", 1_000_000, 3)
    assert (dqn.learning_rate, dqn.train_period, dqn.norm, train.preset) == \
        (2.5e-4, 1, "none", "minatar")


def test_the_input_255_diagnosis_changes_only_the_networks_input(monkeypatch, capsys):
    """minatar_diagnose.py's input-255: the same parameters give the plain network's
    Q-values on obs / 255; an unknown job is refused before anything is changed."""
    import jax
    import jax.numpy as jnp

    from qlearn.networks import catalog

    diagnose = load_benchmark("minatar_diagnose")
    monkeypatch.setattr(catalog, "MinAtarQNetwork", catalog.MinAtarQNetwork)  # restored after
    monkeypatch.setenv("QLEARN_CACHE_DIR", "/somewhere")
    plain = catalog.make_network("minatar_cnn", 5, (), norm="layer_norm")
    with pytest.raises(SystemExit, match="unknown job 'Pong__pqn'"):
        diagnose.main(["--change", "input-255", "--jobs", "Pong__pqn"])
    assert catalog.make_network("minatar_cnn", 5, ()).__class__ is type(plain)
    # the program cache keys on configs and source files, not on a swapped class: off
    assert os.environ["QLEARN_CACHE_DIR"] == ""
    diagnose.apply(["input-255"])
    scaled = catalog.make_network("minatar_cnn", 5, (), norm="layer_norm")
    obs = jax.random.uniform(jax.random.PRNGKey(1), (3, 10, 10, 4)) < 0.3
    params = plain.init(jax.random.PRNGKey(0), obs)
    assert jax.tree_util.tree_structure(scaled.init(jax.random.PRNGKey(0), obs)) == \
        jax.tree_util.tree_structure(params)
    expected = plain.apply(params, obs.astype(jnp.float32) / 255.0)
    assert jnp.allclose(scaled.apply(params, obs), expected, atol=1e-6)
    assert not jnp.allclose(scaled.apply(params, obs), plain.apply(params, obs), atol=1e-3)


def test_the_time_limit_diagnosis_makes_the_limit_a_termination_and_nothing_else(monkeypatch):
    """time-limit-terminates: Freeway (which never terminates on its own) ends at its time
    limit as a termination; before it, and in every observation and reward, the same game;
    no network is swapped."""
    import jax

    from qlearn.envs import gymnax_modules
    from qlearn.networks import catalog

    diagnose = load_benchmark("minatar_diagnose")
    monkeypatch.setattr(gymnax_modules, "make", gymnax_modules.make)  # restored after
    monkeypatch.setattr(catalog, "MinAtarQNetwork", catalog.MinAtarQNetwork)
    plain_env, params = gymnax_modules.make("Freeway-MinAtar")
    network = catalog.MinAtarQNetwork
    diagnose.apply(["time-limit-terminates"])
    assert catalog.MinAtarQNetwork is network
    ended_env, _ = gymnax_modules.make("Freeway-MinAtar")
    params = params.replace(max_steps_in_episode=3)
    key = jax.random.PRNGKey(0)
    plain_state = ended_state = plain_env.reset(key, params)[1]
    for t in range(1, 4):
        key, step_key = jax.random.split(key)
        plain = plain_env.step(step_key, plain_state, 1, params)
        ended = ended_env.step(step_key, ended_state, 1, params)
        plain_state, ended_state = plain[1], ended[1]
        assert (plain[0] == ended[0]).all() and plain[2] == ended[2]
        assert bool(plain[4]) == bool(ended[4]) == (t == 3)  # truncated at the limit
        assert not plain[3] and bool(ended[3]) == (t == 3)   # terminated: only the changed


def test_the_he_normal_diagnosis_is_the_same_function_with_other_initial_weights():
    """he-normal: nn.Conv and nn.Dense with He-normal kernels, the same function as qlearn's
    network given the same weights; its initial kernels are sqrt(2) times LeCun's spread."""
    import jax
    import jax.numpy as jnp

    from qlearn.networks import catalog

    diagnose = load_benchmark("minatar_diagnose")
    plain = catalog.make_network("minatar_cnn", 5, (), norm="layer_norm")
    he = diagnose.network(["he-normal"])(num_actions=5, norm="layer_norm")
    obs = jax.random.uniform(jax.random.PRNGKey(1), (3, 10, 10, 4)) < 0.3
    ours, theirs = plain.init(jax.random.PRNGKey(0), obs), he.init(jax.random.PRNGKey(0), obs)
    renamed = {"params": {"Conv_0": ours["params"]["PatchConv_0"],
                          **{k: v for k, v in ours["params"].items() if k != "PatchConv_0"}}}
    assert jax.tree_util.tree_structure(renamed) == jax.tree_util.tree_structure(theirs)
    assert jnp.allclose(he.apply(renamed, obs), plain.apply(ours, obs), atol=1e-5)
    ratio = jnp.std(theirs["params"]["Dense_0"]["kernel"]) / \
        jnp.std(ours["params"]["Dense_0"]["kernel"])
    assert 1.3 < float(ratio) < 1.53  # sqrt(2), up to the draws


def test_a_diagnosis_sets_agent_fields_of_the_suites_job(suite, monkeypatch, tmp_path, capsys):
    """minatar_diagnose.py --set: the job's config with just those fields changed, its
    own folder named by them; a suite-owned or unknown field and a malformed item are
    one-line refusals before anything trains."""
    import dataclasses

    diagnose = load_benchmark("minatar_diagnose")
    base, train = suite.resolve("Breakout-MinAtar", "dqn", 1_000_000, 3)
    changed, changed_train = suite.resolve("Breakout-MinAtar", "dqn", 1_000_000, 3,
                                           {"train_period": 4, "learning_rate": 1e-4})
    a, b = dataclasses.asdict(base), dataclasses.asdict(changed)
    assert {k for k in a if a[k] != b[k]} == {"train_period", "learning_rate"}
    assert (changed.train_period, changed.learning_rate) == (4, 1e-4)
    assert changed_train == train
    assert diagnose.field_value("4") == 4 and diagnose.field_value("1e-4") == 1e-4
    assert diagnose.field_value("true") is True and diagnose.field_value("huber") == "huber"

    monkeypatch.setattr(diagnose, "DIAGNOSTICS", tmp_path)
    (tmp_path / "train_period=4").mkdir()
    (tmp_path / "train_period=4" / "Breakout-MinAtar__dqn.jsonl").write_text("{}\n")
    assert diagnose.main(["--set", "train_period=4", "--jobs", "Breakout-MinAtar__dqn"]) == 0
    assert json.loads(capsys.readouterr().out) == {"job": "Breakout-MinAtar__dqn",
                                                   "skipped": "result file exists"}
    for argv, message in (
            (["--set", "total_steps=10"], "total_steps=10: is set by the suite"),
            (["--set", "train_perod=4"], "train_perod=4: unknown option; allowed: adam_eps"),
            (["--set", "train_period"], "expected FIELD=VALUE"),
            ([], "nothing to change")):
        with pytest.raises(SystemExit):
            diagnose.main([*argv, "--jobs", "Breakout-MinAtar__dqn"])
        assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train_period=4"]
