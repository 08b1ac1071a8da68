"""Regenerate the tutorial's figures (docs/figures/tutorial/*.png) from short runs.

    python docs/make_figures.py                 # every figure, one short run at a time
    python docs/make_figures.py dqn n_step      # some of them
    python docs/make_figures.py --list
    python docs/make_figures.py --tiny --out DIR   # every figure at a tiny size, into DIR

Each figure is a function below, named as on the command line, running the code the
tutorial page shows and writing the figure where the page reads it. Each training run is
short (20k env steps at most); the wall time of each figure on a 2-core CPU is on the
Benchmarks page. ``--tiny`` lowers every run's counts to TINY's (the docs test's caps, so
that the programs compiled for the tutorial's snippets serve the figures too) and proves
that each figure's code still runs; tests/test_docs.py runs it into a temporary folder.

The Benchmarks page's figures in docs/figures/ (not tutorial/) are longer runs, made
only when named: figure4_cartpole, figure4_minatar, multistep_cartpole and
multistep_minatar (``--list`` gives each one's budget).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCHMARK_OUT = Path(__file__).resolve().parent / "figures"
OUT = BENCHMARK_OUT / "tutorial"
# --tiny: the most a run may ask for (tests/test_docs.py's CAPS); None: as written
TINY = {"total_steps": 2_000, "seeds": 2, "num_eval_episodes": 5, "num_episodes": 40,
        "num_seeds": 2, "eval_period": 1_000}
_CAPS: dict | None = None


def _sized(**counts):
    """``counts`` as written, or each lowered to TINY's cap under ``--tiny``."""
    if _CAPS is None:
        return counts
    return {k: min(v, _CAPS[k]) if k in _CAPS else v for k, v in counts.items()}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def gridworld():
    """Tutorial 1-3: the lecture's sequence, as ``qlearn gridworld`` writes it (policy
    iteration from "always right", Q-learning's arrows, greedy vs epsilon-greedy), plus
    the sparse reward's value of "always right" and value iteration's convergence."""
    from qlearn.envs.gridworld import RIGHT, always_action, make_gridworld
    from qlearn.experiment.tabular_run import GridworldConfig, run_gridworld
    from qlearn.tabular import figures, planning

    with tempfile.TemporaryDirectory() as folder:
        run_gridworld(GridworldConfig(**_sized(num_episodes=GridworldConfig.num_episodes,
                                               num_seeds=GridworldConfig.num_seeds)),
                      Path(folder) / "gridworld")
        for name in ("policy_iteration", "q_learning", "exploration"):
            shutil.copy(Path(folder) / "gridworld" / f"{name}.png", OUT / f"{name}.png")

    mdp = make_gridworld(5, 5)
    always_right = always_action(mdp, RIGHT)
    v = planning.policy_evaluation(mdp, always_right, gamma=0.9)
    figures.policy_figure(mdp, [dict(v=v, policy=always_right,
                                     title="V of 'always move right', gamma 0.9")],
                          OUT / "gridworld_always_right.png", ncols=1,
                          suptitle="5x5 GridWorld: reward 1 on entering G, 0 elsewhere")

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=120)
    for gamma in (0.5, 0.9, 0.99):
        vi = planning.value_iteration(mdp, gamma=gamma)
        ax.semilogy(np.arange(1, vi.num_iterations + 1), vi.residuals,
                    marker=".", label=f"gamma = {gamma:g} ({vi.num_iterations} sweeps)")
    ax.set_xlabel("sweep k of value iteration")
    ax.set_ylabel("max_s |V_k+1(s) - V_k(s)|")
    ax.set_title("value iteration on the 5x5 GridWorld", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "value_iteration.png")
    plt.close(fig)


def exploration():
    """Tutorial 3: greedy, epsilon-greedy and Boltzmann exploration from a zero table."""
    from qlearn.envs.gridworld import make_env, make_gridworld
    from qlearn.tabular import figures, planning, td

    mdp = make_gridworld(5, 5)
    env, env_params = make_env(mdp)
    q_star = planning.value_iteration(mdp, gamma=0.9).q
    run = td.TDRunConfig(**_sized(num_episodes=200, num_evals=10, num_seeds=8))
    settings = {"greedy only (eps=0)": dict(epsilon_start=0.0, epsilon_end=0.0),
                "epsilon-greedy (eps=0.5)": dict(epsilon_start=0.5, epsilon_end=0.5),
                "Boltzmann (T=0.1)": dict(exploration="boltzmann", temperature_start=0.1,
                                          temperature_end=0.1)}
    runs = {}
    for label, options in settings.items():
        config = td.TDConfig(algo="q_learning", gamma=0.9, learning_rate=0.5, **options)
        state, _ = td.train(td.make_trainer(config, run, env, env_params, q_star=q_star))
        runs[label] = dict(successes=np.asarray(state.episode_returns) > 0,
                           q=np.asarray(state.q[0]))
    figures.exploration_figure(mdp, runs, OUT / "exploration_three.png")


def _train_runs(settings: dict, env: str, **options) -> dict[str, list[dict]]:
    import qlearn

    runs = {}
    for label, config in settings.items():
        result = qlearn.train(config, env=env, **_sized(**options))
        runs[label] = result.metrics
    return runs


def dqn():
    """Tutorials 4 and 5: hard target copies, Polyak targets and K = 4 gradient steps on
    CartPole-v1 (learning curves), and the same runs' average max-Q (Figure 4 style)."""
    import qlearn
    from qlearn.experiment.compare import figure_return_and_q
    from qlearn.experiment.plots import learning_curves

    settings = {
        "hard copy every 200 env steps (default)": qlearn.DQNConfig(),
        "Polyak, tau 0.005 every step": qlearn.DQNConfig(tau=0.005, target_update_period=1),
        "K = 4 gradient steps per 16 env steps": qlearn.DQNConfig(num_gradient_steps=4),
    }
    runs = _train_runs(settings, "CartPole-v1", seeds=3, total_steps=20_000)
    learning_curves(runs, OUT / "dqn_targets.png", title="DQN on CartPole-v1, 20k env steps")
    figure_return_and_q(runs, OUT / "average_max_q.png")


def double_dqn():
    """Tutorial 6: ``qlearn demo overestimation`` (DQN vs Double DQN on Sutton & Barto's
    maximisation-bias task), 10 seeds: estimate (solid) against true return (dashed)."""
    import qlearn
    from qlearn.api import compare
    from qlearn.cli.commands import _OVERESTIMATION_DEMO as DEMO  # the demo's own values

    with tempfile.TemporaryDirectory() as folder:
        compare({"double_q": [False, True]}, qlearn.DQNConfig(**DEMO["config"]),
                env=DEMO["env"], out=Path(folder) / "double",
                **_sized(seeds=10, **DEMO["options"]))
        shutil.copy(Path(folder) / "double" / "start_estimate_vs_truth.png",
                    OUT / "double_dqn.png")


def n_step():
    """Tutorial 7: one-step against 3-step targets (uncorrected and Retrace) on CartPole."""
    import qlearn
    from qlearn.experiment.plots import learning_curves

    settings = {"n = 1": qlearn.DQNConfig(),
                "n = 3, uncorrected": qlearn.DQNConfig(n_step=3),
                "n = 3, Retrace (lambda 0.9)": qlearn.DQNConfig(
                    n_step=3, multi_step_correction="retrace")}
    runs = _train_runs(settings, "CartPole-v1", seeds=3, total_steps=20_000)
    learning_curves(runs, OUT / "n_step.png", title="n-step targets on CartPole-v1")


def observations():
    """Tutorial 8: what the networks see, MinAtar Breakout's 10x10x4 channels and an
    Atari Breakout 84x84x4 preprocessed frame stack (random actions, no learning)."""
    import jax

    from qlearn.envs import registry
    from qlearn.envs.atari import make_atari

    plt = _pyplot()
    env, params = registry.make("Breakout-MinAtar")
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key, params)
    for _ in range(6):
        key, k_act, k_step = jax.random.split(key, 3)
        obs, state = env.step(k_step, state, env.action_space(params).sample(k_act),
                              params)[:2]
    obs = np.asarray(obs)
    fig, axes = plt.subplots(1, obs.shape[-1], figsize=(2.2 * obs.shape[-1], 2.6), dpi=120)
    for c, ax in enumerate(axes):
        ax.imshow(obs[..., c], cmap="gray_r", vmin=0, vmax=1)
        ax.set_title(f"channel {c}", fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle("Breakout-MinAtar observation: 10 x 10 x 4 binary channels "
                 "(paddle, ball, trail, bricks)", fontsize=9)
    fig.tight_layout()
    fig.savefig(OUT / "minatar_observation.png")
    plt.close(fig)

    atari = make_atari("ALE/Breakout-v5")
    frames, _ = atari.reset(seed=0)
    for _ in range(20):
        frames, *_ = atari.step(1)          # FIRE launches the ball
    frames = np.asarray(frames)
    atari.close()
    stack = frames if frames.shape[0] == 4 else np.moveaxis(frames, -1, 0)
    fig, axes = plt.subplots(1, 4, figsize=(8.8, 2.6), dpi=120)
    for i, ax in enumerate(axes):
        ax.imshow(stack[i], cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"frame t-{3 - i}" if i < 3 else "frame t", fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle("ALE/Breakout-v5 after DQN's preprocessing: 4 stacked 84 x 84 grayscale "
                 "frames (frame skip 4, max over the last two)", fontsize=9)
    fig.tight_layout()
    fig.savefig(OUT / "atari_observation.png")
    plt.close(fig)


def cem():
    """Tutorial 9: the cross-entropy method maximising a 1-D function, iteration by
    iteration (QT-Opt's argmax over a box)."""
    import jax
    import jax.numpy as jnp

    from qlearn.core.cem import cem_maximize

    def q(a):                                    # a bimodal "Q(s, .)" on [-2, 2]
        return jnp.exp(-4 * (a - 1.2) ** 2) + 0.6 * jnp.exp(-4 * (a + 1.0) ** 2)

    plt = _pyplot()
    grid = np.linspace(-2, 2, 400)
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=120)
    ax.plot(grid, np.asarray(q(jnp.asarray(grid))), color="black", label="Q(s, a)")
    for iterations in (1, 2, 3):
        result = cem_maximize(lambda a: q(a[..., 0]), jax.random.PRNGKey(0), low=-2.0,
                              high=2.0, init_mean=jnp.zeros((1, 1)),
                              init_std=jnp.ones((1, 1)), num_samples=64, num_elites=6,
                              num_iterations=iterations)
        mean, std = float(result.mean[0, 0]), float(result.std[0, 0])
        line, = ax.plot(grid, 0.25 * np.exp(-0.5 * ((grid - mean) / max(std, 1e-3)) ** 2),
                        linestyle="--", label=f"Gaussian after {iterations} iteration"
                        f"{'s' if iterations > 1 else ''} (mean {mean:.2f}, std {std:.2f})")
        ax.plot(float(result.action[0, 0]), float(result.score[0]), "o",
                color=line.get_color())
    ax.set_xlabel("action a (the box [-2, 2])")
    ax.set_ylabel("Q(s, a); Gaussian density (scaled)")
    ax.set_title("CEM: 64 samples, 6 elites (QT-Opt's setting); dots: best sample", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(OUT / "cem.png")
    plt.close(fig)


def qt_opt():
    """Tutorial 9: QT-Opt on Pendulum-v1, 1 seed, 20k env steps."""
    from qlearn.agents.qt_opt import QTOptConfig
    from qlearn.experiment.plots import learning_curves

    runs = _train_runs({"QT-Opt, defaults": QTOptConfig()}, "Pendulum-v1", seeds=1,
                       total_steps=20_000)
    learning_curves(runs, OUT / "qt_opt_pendulum.png",
                    title="QT-Opt on Pendulum-v1 (JAX-native), 20k env steps")


def _figure4(env: str, configs: dict, out: str, **options) -> None:
    """DQN configurations (label -> config) on ``env``, 5 vmapped seeds each: Figure 4's
    two panels."""
    from qlearn.experiment.compare import figure_return_and_q

    runs = _train_runs(configs, env, seeds=5, **options)
    figure_return_and_q(runs, BENCHMARK_OUT / out,
                        legend_title=f"{env}, {options['total_steps'] // 1000}k env steps")


def figure4_cartpole():
    """Benchmarks page: Mnih et al. (2013) Figure 4 at CPU scale, DQN with the base the
    defaults' sweep started from and with the defaults, on CartPole-v1, 5 seeds each,
    100k env steps (greedy evaluation every 2k)."""
    import qlearn

    # the base of the defaults' sweep (the text on the Diagnostics page reads this line)
    # beside the defaults
    before = qlearn.DQNConfig(norm="none", learning_rate_decay=False, learning_rate=1e-2,
                              target_update_period=400)
    _figure4("CartPole-v1", {"DQN, defaults before the sweep (lr 1e-2 constant)": before,
                             "DQN, defaults now (LayerNorm, lr 5e-3 decaying)":
                                 qlearn.DQNConfig()},
             "figure4_cartpole.png", total_steps=100_000, eval_period=2_000)


def figure4_minatar():
    """Benchmarks page: Figure 4 on Breakout-MinAtar, an MLP on the 10x10x4 frames
    (buffer 100k, epsilon over 100k steps, lr 1e-3), 5 seeds, 400k env steps."""
    import qlearn

    # the base of the published run: the defaults' sweep's base (no norm, constant step
    # size, target copy every 400 env steps)
    config = qlearn.DQNConfig(buffer_size=100_000, epsilon_decay_steps=100_000,
                              learning_rate=1e-3, norm="none", learning_rate_decay=False,
                              target_update_period=400)
    _figure4("Breakout-MinAtar", {"DQN (MLP), lr 1e-3, buffer 100k": config},
             "figure4_breakout_minatar.png", total_steps=400_000, eval_period=10_000)


def _multistep(env: str, out: str, *options: str) -> None:
    """``benchmarks/multistep.py`` on one env (its table and JSON lines printed), its
    curves.png copied to docs/figures/``out``."""
    import subprocess

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "multistep.py"
    if _CAPS is not None:
        options += ("--seeds", "1", "--total-steps", str(_CAPS["total_steps"]))
    with tempfile.TemporaryDirectory() as folder:
        subprocess.run([sys.executable, str(script), "--env", env, "--out", folder, *options],
                       check=True)
        shutil.copy(Path(folder) / env / "curves.png", BENCHMARK_OUT / out)


def multistep_cartpole():
    """Benchmarks page: n-step targets and corrections on CartPole-v1 (7 configurations),
    3 seeds each, 100k env steps: ``benchmarks/multistep.py --seeds 3``."""
    _multistep("CartPole-v1", "multistep_cartpole.png", "--seeds", "3")


def multistep_minatar():
    """Benchmarks page: n-step targets and corrections on Breakout-MinAtar (Figure 4's
    MLP settings), 2 seeds each (the table has 5), 400k env steps (about 15 CPU-minutes)."""
    _multistep("Breakout-MinAtar", "multistep_breakout_minatar.png", "--seeds", "2")


FIGURES = {f.__name__: f for f in (gridworld, exploration, dqn, double_dqn, n_step,
                                   observations, cem, qt_opt)}
# the Benchmarks page's figures (docs/figures/), longer runs: only when named
BENCHMARK_FIGURES = {f.__name__: f for f in (figure4_cartpole, figure4_minatar,
                                             multistep_cartpole, multistep_minatar)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    every = {**FIGURES, **BENCHMARK_FIGURES}
    parser.add_argument("names", nargs="*",
                        help=f"figures (default: the tutorial's, {', '.join(FIGURES)}; "
                        f"benchmark figures when named: {', '.join(BENCHMARK_FIGURES)})")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--tiny", action="store_true",
                        help="every run at a tiny size (TINY), to prove the figures still draw")
    parser.add_argument("--out", type=Path, default=None,
                        help="write the figures under OUT (tutorial ones in OUT/tutorial)")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(f"{name}: {' '.join(f.__doc__.split(chr(10) * 2)[0].split())}"
                        for name, f in every.items()))
        return 0
    unknown = [n for n in args.names if n not in every]
    if unknown:
        parser.error(f"unknown figure {unknown[0]!r}; allowed: {', '.join(every)}")
    global OUT, BENCHMARK_OUT, _CAPS
    if args.out is not None:
        BENCHMARK_OUT, OUT = args.out, args.out / "tutorial"
    _CAPS = TINY if args.tiny else None
    OUT.mkdir(parents=True, exist_ok=True)
    for name in args.names or FIGURES:
        start = time.perf_counter()
        every[name]()
        print(f"{name}: {time.perf_counter() - start:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
