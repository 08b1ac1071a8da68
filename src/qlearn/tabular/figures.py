"""Pictures of tabular solutions: the greedy policy as arrows over the grid, V as a heat map.

``render_text`` draws the same in the terminal; ``policy_figure`` writes a PNG (one panel
per (V, policy) pair, e.g. every policy-iteration step); ``exploration_figure`` the
lecture's point that a greedy agent on a zero-initialised table never finds a sparse goal.
Only grid MDPs (``mdp.grid_shape`` set) can be drawn. Matplotlib runs headless (Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qlearn.tabular.mdp import MDP

_GLYPHS = {(-1, 0): "↑", (0, 1): "→", (1, 0): "↓", (0, -1): "←"}
NO_DECISION = "GHC#"  # cells without an action: goal, hole, cliff, wall


def _decision_cells(mdp: MDP) -> np.ndarray:
    """[S] bool: grid cells where the agent acts (not goal, hole, cliff or wall)."""
    cells = "".join(mdp.cells) if mdp.cells is not None else "." * mdp.num_states
    return np.array([c not in NO_DECISION for c in cells])


def _policy_actions(mdp: MDP, policy=None, q=None, tol: float = 1e-6):
    """[S] action index, or -1 where Q ties across all actions (no preference yet)."""
    if policy is not None:
        return np.asarray(policy)
    q = np.asarray(q)
    actions = np.argmax(q, axis=-1)
    undecided = (q.max(-1) - q.min(-1)) <= tol
    return np.where(undecided, -1, actions)


def _require_grid(mdp: MDP):
    if mdp.grid_shape is None or mdp.action_deltas is None:
        raise ValueError(f"{mdp.name} is not a grid world; it has no arrow picture")


def render_text(mdp: MDP, v, policy=None, q=None, title: str | None = None,
                precision: int = 2) -> str:
    """The policy as arrows and V as numbers, one grid row per text line.

    Args:
      mdp: a grid MDP.
      v: [S] values.
      policy: [S] int actions; or give q [S, A] (its greedy action; "·" where every
        action ties, e.g. a state the learner never visited).
    Returns:
      multi-line string (cells: "G" goal, "H" hole, "C" cliff, "#" wall).
    """
    _require_grid(mdp)
    rows, cols = mdp.grid_shape
    actions = _policy_actions(mdp, policy, q)
    decision = _decision_cells(mdp)
    cells = "".join(mdp.cells) if mdp.cells is not None else "." * mdp.num_states
    v = np.asarray(v)
    width = max(len(f"{x:.{precision}f}") for x in v[decision]) if decision.any() else 4
    lines = [title] if title else []
    for r in range(rows):
        parts = []
        for c in range(cols):
            s = r * cols + c
            if not decision[s]:
                parts.append(cells[s].center(width + 2))
                continue
            a = int(actions[s])
            glyph = "·" if a < 0 else _GLYPHS.get(tuple(mdp.action_deltas[a]), "?")
            parts.append(f"{v[s]:>{width}.{precision}f} {glyph}")
        lines.append(" ".join(parts))
    return "\n".join(lines)


def draw_policy(ax, mdp: MDP, v, policy=None, q=None, title: str | None = None,
                annotate: bool | None = None, vmin=None, vmax=None):
    """Draw V as a heat map with the policy's arrows on a matplotlib Axes.

    Args:
      ax: the Axes.
      mdp: a grid MDP.
      v: [S] values (colour).
      policy: [S] int actions, or q [S, A] (greedy arrows; faint where all actions tie,
        showing argmax's lowest-index choice, which a greedy agent then takes).
      annotate: write the value in each cell (default: grids up to 10x10).
      vmin: the value at the bottom of the colour range (share it across panels to
        compare them).
      vmax: the value at its top.
    Returns:
      the image artist (for a colour bar).
    """
    _require_grid(mdp)
    rows, cols = mdp.grid_shape
    actions = _policy_actions(mdp, policy, q)
    decision = _decision_cells(mdp)
    cells = "".join(mdp.cells) if mdp.cells is not None else "." * mdp.num_states
    grid = np.ma.masked_array(np.asarray(v, float).reshape(rows, cols),
                              mask=~decision.reshape(rows, cols))
    import matplotlib

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#d9d9d9")
    image = ax.imshow(grid, cmap=cmap, vmin=vmin, vmax=vmax)
    annotate = rows * cols <= 100 if annotate is None else annotate
    for s in range(mdp.num_states):
        r, c = divmod(s, cols)
        if not decision[s]:
            colour = {"#": "black", "H": "#1f4e9c", "C": "#9c1f1f", "G": "#1f7a1f"}.get(
                cells[s], "black")
            if cells[s] == "#":
                ax.add_patch(matplotlib.patches.Rectangle((c - 0.5, r - 0.5), 1, 1,
                                                          color="black"))
            else:
                ax.text(c, r, cells[s], ha="center", va="center", fontsize=11,
                        fontweight="bold", color=colour)
            continue
        a = int(actions[s])
        tie = a < 0  # every action ties: draw argmax's choice (action 0) faintly
        dr, dc = mdp.action_deltas[0 if tie else a]
        if (dr, dc) != (0, 0):
            ax.annotate("", xy=(c + 0.32 * dc, r + 0.32 * dr),
                        xytext=(c - 0.32 * dc, r - 0.32 * dr),
                        arrowprops=dict(arrowstyle="-|>", color="white", lw=0.8 if tie else 1.6,
                                        alpha=0.35 if tie else 1.0, shrinkA=0, shrinkB=0))
        if annotate:
            ax.text(c, r + 0.36, f"{v[s]:.2f}", ha="center", va="center", fontsize=6,
                    color="white")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return image


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def policy_figure(mdp: MDP, panels: list[dict], out, ncols: int = 5,
                  suptitle: str | None = None) -> Path:
    """One PNG with a panel per dict(v=..., policy=... or q=..., title=...), shared colours.

    Returns:
      the PNG path.
    """
    plt = _pyplot()
    n = len(panels)
    ncols = min(ncols, n)
    nrows = -(-n // ncols)
    rows, cols = mdp.grid_shape
    size = 2.6 * max(1.0, cols / rows)
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(size * ncols + 0.8, 6.0), 2.6 * nrows + 0.6),
                             dpi=120, squeeze=False)
    decision = _decision_cells(mdp)
    values = np.concatenate([np.asarray(p["v"])[decision] for p in panels])
    vmin, vmax = float(values.min()), float(values.max())
    if vmin == vmax:
        vmin, vmax = vmin - 0.5, vmax + 0.5
    image = None
    for ax, panel in zip(axes.flat, panels):
        image = draw_policy(ax, mdp, panel["v"], panel.get("policy"), panel.get("q"),
                            panel.get("title"), vmin=vmin, vmax=vmax)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, label="V")
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def exploration_figure(mdp: MDP, runs: dict[str, dict], out) -> Path:
    """Goals found per episode for each exploration setting, and each one's greedy arrows.

    Args:
      mdp: the grid MDP.
      runs: label -> dict(successes=[num_seeds, num_episodes] bool (the episode reached
        the goal), q=[S, A] a final table to draw).
      out: PNG path.
    Returns:
      the PNG path.
    """
    plt = _pyplot()
    n = len(runs)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.2 + 3.0 * n, 3.4), dpi=120)
    for label, run in runs.items():
        successes = np.asarray(run["successes"], float)
        cumulative = np.cumsum(successes, axis=1).mean(0)
        axes[0].plot(np.arange(1, successes.shape[1] + 1), cumulative,
                     label=f"{label} ({successes.shape[0]} seeds)")
    axes[0].set_xlabel("episode")
    axes[0].set_ylabel("goals reached (cumulative, mean)")
    axes[0].set_title("from a zero-initialised table", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[0].grid(alpha=0.3)
    for ax, (label, run) in zip(axes[1:], runs.items()):
        q = np.asarray(run["q"])
        draw_policy(ax, mdp, q.max(-1), q=q, title=f"greedy arrows: {label}")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
