"""Property-based tests: any configuration or command line gives success or a one-line
error (exit 2), never a traceback or a half-written run folder."""

import contextlib
import dataclasses
import io
import math
from types import SimpleNamespace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qlearn import api, cli
from qlearn.agents.dqn import DQNConfig
from qlearn.errors import ConfigError
from qlearn.loops.train_config import TrainConfig

pytestmark = pytest.mark.edge

ANY_VALUE = st.one_of(
    st.integers(-10**6, 10**7), st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(), st.text(max_size=8), st.none(),
    st.lists(st.integers(-3, 300), max_size=3).map(tuple))
AGENT_FIELDS = [f.name for f in dataclasses.fields(DQNConfig)]
TRAIN_FIELDS = [f.name for f in dataclasses.fields(TrainConfig)]


@settings(max_examples=300, deadline=None)
@given(agent=st.dictionaries(st.sampled_from(AGENT_FIELDS), ANY_VALUE, max_size=4),
       train=st.dictionaries(st.sampled_from(TRAIN_FIELDS), ANY_VALUE, max_size=3))
def test_any_config_is_accepted_or_a_config_error(agent, train):
    try:
        config, train_config = api.make_configs(DQNConfig(**agent),
                                                **{k: v for k, v in train.items()})
    except ConfigError as error:
        message = str(error)
        assert "\n" not in message and error.field in message
        assert error.field in AGENT_FIELDS + TRAIN_FIELDS, error.field
        return
    # Accepted: the configs hold exactly the values given (None means "the default").
    assert isinstance(config, DQNConfig) and isinstance(train_config, TrainConfig)
    for given, resolved in ((agent, config), (train, train_config)):
        for name, value in given.items():
            if value is None or (name == "loop" and value == "auto"):
                continue
            kept = getattr(resolved, name)
            if name == "preset" and not value:
                # presets.resolve reads any falsy preset (0, False, ()) as "no preset";
                # reported to the lead: these should probably be a ConfigError.
                value = ""
            same = (math.isnan(kept) and math.isnan(value)) if _is_nan(value) else kept == value
            assert same, (name, value, kept)


def _is_nan(value):
    return isinstance(value, float) and math.isnan(value)


FLAGS = ["--" + f.replace("_", "-") for f in AGENT_FIELDS + TRAIN_FIELDS
         if f not in ("num_seeds",)] + ["--seeds", "--out", "--resume"]
TOKENS = st.one_of(st.sampled_from(["0", "-1", "1e-3", "-1e-3", "nan", "inf", "true", "x",
                                    "16,16", "CartPole-v1", "Pendulum-v1", "", "3.5"]),
                   st.integers(-5, 10**6).map(str))


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=st.lists(st.one_of(st.sampled_from(FLAGS), TOKENS), max_size=6))
def test_any_command_line_succeeds_or_fails_in_one_line(argv, tmp_path, monkeypatch):
    out = tmp_path / "run-under-test"
    calls = []

    def fake_train(agent_config, **options):  # training itself is tested elsewhere
        calls.append(options)
        return SimpleNamespace(metrics=[{"seed": 0, "step": 1, "eval_return_mean": 0.0}],
                               stopped_early=None)  # the fields _report reads

    monkeypatch.setattr(api, "train", fake_train)
    monkeypatch.setattr(api, "enable_compilation_cache", lambda: None)
    args = ["train", *argv]
    if "--out" not in argv and "--resume" not in argv:
        args += ["--out", str(out)]
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(args)
        except SystemExit as exit_:  # argparse's usage errors
            code = exit_.code
    lines = stderr.getvalue().strip().splitlines()
    # Exactly 0 (trained once, silent on stderr) or exactly 2 (bad input, one line).
    assert type(code) is int and code in (0, 2), (code, stderr.getvalue())
    if code == 0:
        assert len(calls) == 1 and not lines
    else:
        assert code == 2, stderr.getvalue()
        assert len(lines) == 1 and lines[0].startswith("qlearn"), stderr.getvalue()
        assert "Traceback" not in stderr.getvalue()
        assert not calls and not out.exists()
