"""A seeded fuzz test of the CLI (issue #43): a few hundred command lines, each with at
least one bad input (a flag value its parser or its config's checks refuse, an unknown
flag, a path that cannot be used, a spec file of garbage), run through every command's
parsing and validation. Each must be refused with exit status 2 and one line on stderr,
no traceback, and nothing written; none may reach the work itself (building a trainer
or a tabular run raises here)."""

import argparse
import os
import random

import pytest

import qlearn
from qlearn.cli import build_parser
from qlearn.cli import flags as cli_flags

pytestmark = pytest.mark.edge

COMMANDS = ("train", "collect", "compare", "sweep", "evaluate", "plot", "tabular",
            "gridworld", "demo")
CASES_PER_BLOCK = 50
BLOCKS = 6

# values no parser of that kind accepts
_BAD_NUMBERS = ["abc", "", "1.2.3", "--", "0x", " ", "1e", "nan?"]
_BAD_INTS = _BAD_NUMBERS + ["1.5", "1e3", "2**8"]
_BAD_BOOLS = ["maybe", "", "2", "tru", "yes please"]
_BAD_SIZES = ["", "a,b", "128,,128", "64,x"]
# flags whose value is free text or a path: fuzzed by the path cases instead
_FREE = {"out", "resume", "spec", "run", "runs", "video", "ray_address", "policy",
         "offline", "metric"}


class ReachedWork(AssertionError):
    """A command line meant to be refused got as far as building its run."""


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    """A finished tiny run, a file, and a valid sweep spec, outside every case's folder."""
    root = tmp_path_factory.mktemp("fixtures")
    run = root / "run"
    qlearn.train(qlearn.DQNConfig(hidden_sizes=(8,), batch_size=16, buffer_size=400,
                                  learning_starts=100),
                 env="CartPole-v1", total_steps=400, eval_period=200, num_envs=4,
                 num_eval_episodes=1, num_heldout_states=8, out=run, tensorboard=False)
    (root / "file.txt").write_text("a file\n")
    (root / "spec.yaml").write_text("env: CartPole-v1\nseeds: 1\ntotal_steps: 400\n"
                                    "space:\n  learning_rate: [0.001, 0.0005]\n")
    return root


@pytest.fixture
def no_work(monkeypatch):
    """Building a trainer or a tabular run raises ReachedWork."""
    from qlearn.experiment import tabular_run
    from qlearn.loops import select

    def reached(*args, **kwargs):
        raise ReachedWork("the command line was accepted")

    monkeypatch.setattr(select, "make_trainer", reached)
    for name in ("_run_td", "_run_planning", "_gridworld"):
        monkeypatch.setattr(tabular_run, name, reached)


def _options(command: str) -> list[argparse.Action]:
    """The optional flags of ``command`` that take a value (not help or store_true)."""
    parser = build_parser("dqn", command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [action for action in sub.choices[command]._actions
            if action.option_strings and action.dest not in _FREE and action.nargs != 0
            and action.dest != "help"]


def _bad_value(action: argparse.Action, rng: random.Random) -> str:
    """A value that ``action`` refuses, whatever its field: by its parser's kind."""
    if action.choices is not None:
        return f"zz{rng.randrange(1000)}"
    kind = action.type
    if kind is int:
        return rng.choice(_BAD_INTS)
    if kind is float:
        return rng.choice(_BAD_NUMBERS)
    if kind is cli_flags.parse_bool:
        return rng.choice(_BAD_BOOLS)
    if kind is cli_flags.parse_sizes:
        return rng.choice(_BAD_SIZES)
    name = getattr(kind, "__name__", "")
    if "list" in getattr(kind, "__qualname__", "") or name.startswith("parse_list"):
        return rng.choice(["", "1,,2", "abc,def", ","])
    if kind in (None, str):  # a name from a fixed set (env, exploration, network, ...)
        return f"zz{rng.randrange(1000)}-nothing"
    return rng.choice(["", "abc", "1,,2", "--"])


def _path_cases(fixtures) -> list[list[str]]:
    """Command lines whose paths or files cannot be used."""
    odd = os.fsdecode(b"run\xff")  # a name that is not UTF-8
    spec = fixtures / "spec.yaml"
    long_name = "a" * 300
    file_parent = str(fixtures / "file.txt" / "x")
    garbage = []
    for i, content in enumerate([b"\xff\xfe\x00garbage", b"{", b"[1, 2]", b"space: 3\n",
                                 b"", b"env: CartPole-v1\nspace:\n  learning_rate: [abc]\n",
                                 b"env: CartPole-v1\nbogus_key: 1\nspace: {}\n",
                                 b"env: NoSuchEnv-v9\nspace:\n  batch_size: [16]\n"]):
        path = fixtures / f"garbage{i}.yaml"
        path.write_bytes(content)
        garbage.append(["sweep", str(path), "--out", "sweep"])
    return garbage + [
        ["train", "--out", ""], ["train", "--out", file_parent], ["train", "--out", long_name],
        ["train", "--resume", "no-such-run"], ["train", "--resume", odd],
        ["train", "--resume", str(fixtures / "run"), "--learning-rate", "0.1"],
        ["train", "--offline", "no-such-data.npz", "--algo", "qt_opt"],
        ["collect", "--env", "CartPole-v1", "--out", file_parent],
        ["collect", "--env", "CartPole-v1", "--out", "d.npz", "--policy", "no-such-run"],
        ["compare", "--learning-rate", "1e-3,1e-3"], ["compare", "--out", file_parent],
        ["sweep", "no-such-spec.yaml"], ["sweep", str(spec), "--out", file_parent],
        ["evaluate", "no-such-run"], ["evaluate", odd], ["evaluate", str(fixtures / "file.txt")],
        ["evaluate", str(fixtures / "run"), "--video", file_parent],
        ["plot", "no-such-run"], ["plot", str(fixtures / "run"), "--out", file_parent],
        ["plot", str(fixtures / "run"), "--metric", "no_such_metric", "--out", "f.png"],
        ["tabular", "--out", file_parent], ["gridworld", "--out", long_name],
        ["train", "--no-such-flag", "1"], ["tabular", "--episodes"], ["nonsense"],
    ]


def _base(command: str, fixtures) -> list[str]:
    """A command line of ``command`` that is valid before the fuzzed flags are added."""
    return {"collect": ["collect", "--env", "CartPole-v1", "--out", "data.npz"],
            "sweep": ["sweep", str(fixtures / "spec.yaml"), "--out", "sweep"],
            "evaluate": ["evaluate", str(fixtures / "run")],
            "plot": ["plot", str(fixtures / "run"), "--out", "figure.png"],
            "tabular": ["tabular", "--out", "tab"], "gridworld": ["gridworld", "--out", "grid"],
            "demo": ["demo", "overestimation", "--out", "demo"],
            "train": ["train", "--out", "run"],
            "compare": ["compare", "--out", "cmp"]}[command]


def _cases(block: int, fixtures) -> list[list[str]]:
    rng = random.Random(1000 + block)
    options = {command: _options(command) for command in COMMANDS}
    cases = []
    for _ in range(CASES_PER_BLOCK):
        command = rng.choice(COMMANDS)
        argv = _base(command, fixtures)
        chosen = rng.sample(options[command], k=min(len(options[command]),
                                                    rng.choice((1, 1, 2))))
        for action in chosen:
            argv += [rng.choice(action.option_strings), _bad_value(action, rng)]
        if not chosen:  # a command whose flags are all free text or paths (plot)
            argv += [f"--zz{rng.randrange(1000)}", "1"]
        cases.append(argv)
    return cases


def _snapshot(folder) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_size for p in folder.rglob("*")
            if ".lock" not in p.name}


def _check_refused(argv, run_cli, case_dir, fixtures, before):
    try:
        code, _, err = run_cli(argv)
    except ReachedWork:
        pytest.fail(f"accepted: qlearn {' '.join(map(repr, argv))}")
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err)
    assert len(lines) == 1 and lines[0].startswith("qlearn") and "Traceback" not in err, \
        (argv, err)
    assert list(case_dir.iterdir()) == [], (argv, list(case_dir.iterdir()))
    assert _snapshot(fixtures) == before, argv


@pytest.mark.parametrize("block", range(BLOCKS))
def test_random_bad_flag_values_are_one_line_exit_2_and_write_nothing(
        block, fixtures, no_work, run_cli, tmp_path, monkeypatch):
    before = _snapshot(fixtures)
    for i, argv in enumerate(_cases(block, fixtures)):
        case_dir = tmp_path / f"case{i}"
        case_dir.mkdir()
        monkeypatch.chdir(case_dir)
        _check_refused(argv, run_cli, case_dir, fixtures, before)


def test_bad_paths_and_spec_files_are_one_line_exit_2_and_write_nothing(
        fixtures, no_work, run_cli, tmp_path, monkeypatch):
    cases = _path_cases(fixtures)
    before = _snapshot(fixtures)
    for i, argv in enumerate(cases):
        case_dir = tmp_path / f"case{i}"
        case_dir.mkdir()
        monkeypatch.chdir(case_dir)
        _check_refused(argv, run_cli, case_dir, fixtures, before)
