"""Figures of one simulated trial, in the style of the thesis's figures 4.21-4.26.

Every function takes a :class:`sim.batch.result.TrialResult`, writes one PNG and returns its
path. Matplotlib runs on the non-interactive Agg backend and every figure is closed after
saving, so Monte Carlo batches can call these in a loop without opening windows or
leaking memory (also when drawing fails). World ENU, metres, seconds; the x axis of the
time plots is the iteration k, whose label states the sampling period T (t = k*T).
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from sim.batch.result import TrialResult, pairwise_distances_3d  # noqa: E402

DPI = 120
MANY_AGENTS = 8  #: above this many agents, pairs are drawn as a grey bundle, no legend per pair
_RC = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8}


def agent_colors(n: int) -> list:
    """n distinct colours: tab10 up to 10 agents, tab20 up to 20, then a sampled turbo map."""
    if n <= 10:
        return [plt.get_cmap("tab10")(i) for i in range(n)]
    if n <= 20:
        return [plt.get_cmap("tab20")(i) for i in range(n)]
    return [plt.get_cmap("turbo")(v) for v in np.linspace(0.05, 0.95, n)]


@contextmanager
def _figure(nrows: int, figsize: tuple[float, float], **kw) -> Iterator[tuple]:
    """A new figure (and its axes, always a flat list) that is closed however the block ends."""
    with plt.rc_context(_RC):
        fig, axes = plt.subplots(nrows, 1, figsize=figsize, squeeze=False, **kw)
        try:
            yield fig, list(axes[:, 0])
        finally:
            plt.close(fig)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def _iteration_label(ax, T_s: float) -> None:
    """Label the x axis as iteration k, stating the sampling period (t = k*T)."""
    ax.set_xlabel(f"iteration k   (t = k·T, T = {T_s:g} s)")


def _mark_reached(ax, result: TrialResult, legend: bool = True) -> None:
    """Vertical dotted line at the first iteration in formation, if it was reached."""
    if result.reached_step is not None:
        k = result.reached_step - result.start_step  # from the flight's start, as the report's ticks_to_formation
        label = (f"reached (k={k})" if not result.start_step else f"reached ({k} ticks from the start at k={result.start_step})") if legend else None
        ax.axvline(result.reached_step, color="k", ls=":", lw=1.2, label=label)


def _graph_edges(result: TrialResult) -> list[tuple[int, int]]:
    """Undirected edges (i < j) of the listens-to graph."""
    edges = {(min(i, j), max(i, j)) for i, nbrs in enumerate(result.listens_to) for j in nbrs if i != j}
    return sorted(edges)


def _legend_outside(ax, n_entries: int) -> None:
    if n_entries:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                  ncol=1 if n_entries <= 16 else 2, frameon=False)


def plot_paths(result: TrialResult, path: str | Path) -> Path:
    """Top view (x east, y north, metres, equal aspect) of every agent's horizontal path.

    Start: dot; end: cross; target formation (final centroid of the virtual agents
    z_i = x_i - d_i, plus d_i): hollow circle of the agent's colour. Obstacles: grey disc
    of their radius and a dashed circle of radius + D. Around each final position a thin
    dashed circle of radius D/2: two of them touch exactly when the agents are D apart.
    """
    pos = np.asarray(result.positions_m)
    n = pos.shape[1]
    colors = agent_colors(n)
    D = float(result.D_m)
    z_final = pos[-1] - np.asarray(result.offsets_m)
    target = z_final.mean(axis=0) + np.asarray(result.offsets_m)  # (N, 3)
    with _figure(1, (7.5 if n <= MANY_AGENTS else 9.0, 6.0)) as (fig, (ax,)):
        for ob in result.obstacles:
            c = tuple(ob.center_xy_m)
            ax.add_patch(Circle(c, ob.radius_m, facecolor="0.6", edgecolor="0.35", lw=1, zorder=1))
            ax.add_patch(Circle(c, ob.radius_m + D, fill=False, edgecolor="0.35", ls="--", lw=1, zorder=1))
            if ob.radius_m <= 0:  # a thin post: the disc would be invisible
                ax.plot(*c, "o", color="0.45", ms=4, zorder=1)
        ms = 6 if n <= MANY_AGENTS else 4
        for i in range(n):
            col = colors[i]
            ax.plot(pos[:, i, 0], pos[:, i, 1], color=col, lw=1.6 if n <= MANY_AGENTS else 1.0,
                    label=str(result.ids[i]), zorder=3)
            ax.plot(pos[0, i, 0], pos[0, i, 1], "o", color=col, ms=ms, zorder=4)
            ax.plot(pos[-1, i, 0], pos[-1, i, 1], "x", color=col, ms=ms + 2, mew=2, zorder=5)
            ax.plot(target[i, 0], target[i, 1], "o", mfc="none", mec=col, ms=ms + 6, mew=1.5, zorder=4)
            ax.add_patch(Circle(tuple(pos[-1, i, :2]), D / 2, fill=False, edgecolor=col,
                                ls="--", lw=0.8, zorder=2))
        # Marker legend entries (black) explaining the symbols.
        ax.plot([], [], "o", color="k", ms=5, label="start")
        ax.plot([], [], "x", color="k", ms=7, mew=2, label="end")
        ax.plot([], [], "o", mfc="none", mec="k", ms=10, label="target formation")
        ax.plot([], [], "--", color="k", lw=0.8, label="D/2 around agent")
        if result.obstacles:
            ax.plot([], [], "--", color="0.35", lw=1, label="obstacle + D")
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.margins(0.08)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_title(f"{result.mission}: paths (top view)")
        _legend_outside(ax, n + 5)
        return _save(fig, path)


def _pair_palette(count: int) -> list:
    """Colours for pair and edge lines, never red (red is reserved for D).

    tab10 without red up to 9 pairs, else tab20 without its two reds (repeating past 18).
    """
    if count <= 9:
        return [plt.get_cmap("tab10")(i) for i in range(10) if i != 3][:count]
    base = [plt.get_cmap("tab20")(i) for i in range(20) if i not in (6, 7)]
    return [base[i % len(base)] for i in range(count)]


def _finish_panel(ax, ylabel: str, data: list[np.ndarray], limit_m: float) -> None:
    """Grid, y label, y from 0 (lower if a clearance is negative) to above limit and data."""
    lo = min([0.0] + [float(np.min(d)) for d in data if np.size(d)])
    hi = max([limit_m] + [float(np.max(d)) for d in data if np.size(d)])
    ax.set_ylim(lo - 0.05 * (hi - lo) if lo < 0 else 0.0, hi + 0.08 * (hi - lo))
    ax.grid(True, alpha=0.3)
    ax.set_ylabel(ylabel)
    _legend_outside(ax, len(ax.get_legend_handles_labels()[1]))


def _limit_line(ax, value: float, name: str, color: str, ls: str) -> None:
    """Horizontal limit line with its legend entry and a text label at the right end."""
    ax.axhline(value, color=color, ls=ls, lw=1.6, label=f"{name} = {value:g} m", zorder=4)
    ax.annotate(name, xy=(1.0, value), xycoords=("axes fraction", "data"), xytext=(-4, 3),
                textcoords="offset points", ha="right", va="bottom", color=color, fontweight="bold",
                bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5), zorder=5)


def plot_distances(result: TrialResult, path: str | Path) -> Path:
    """Distances per iteration, in stacked panels sharing the iteration axis.

    Top: horizontal distance (m) of every agent pair against the red line D. With
    connectivity on (E_m not None): the 3D length (m) of every edge of the listens-to
    graph against a line at E. With obstacles: horizontal distance (m) of every agent to
    each obstacle's surface (dashed, agent colours as in the paths figure) against D.
    For more than MANY_AGENTS agents the pairs (edges) are a thin grey bundle with the
    minimum over pairs (maximum over edges) in black, and obstacle clearances are the
    minimum over agents.
    """
    pos = np.asarray(result.positions_m)
    k = np.arange(pos.shape[0])
    n = pos.shape[1]
    many = n > MANY_AGENTS
    ids = result.ids
    iu = np.triu_indices(n, 1)
    dpair = result.pair_distances_m()[:, iu[0], iu[1]]  # (K+1, P)
    clear = result.obstacle_clearances_m()  # (K+1, N, M)
    edges = _graph_edges(result) if result.E_m is not None else []
    panels = ["pairs"] + (["edges"] if result.E_m is not None else [])
    panels += ["obstacles"] if result.obstacles else []
    palette = _pair_palette(dpair.shape[1])
    with _figure(len(panels), (9.0, 1.0 + 3.0 * len(panels)), sharex=True) as (fig, axes):
        ax = axes[panels.index("pairs")]
        if many:
            ax.plot(k, dpair, color="0.75", lw=0.4)
            ax.plot(k, dpair.min(axis=1), color="k", lw=1.8, label="min over pairs")
        elif dpair.size:
            for p, (i, j) in enumerate(zip(*iu)):
                ax.plot(k, dpair[:, p], lw=1.4, color=palette[p], label=f"{ids[i]}-{ids[j]}")
        else:
            ax.text(0.5, 0.5, "single agent: no pairs", transform=ax.transAxes, ha="center", color="0.4")
        _limit_line(ax, result.D_m, "D", "red", "-")
        for other in axes:
            _mark_reached(other, result, legend=other is ax)
        extra = " and to obstacles" if result.obstacles else ""
        ax.set_title(f"{result.mission}: distances between agents{extra}")
        _finish_panel(ax, "horizontal\ndistance (m)", [dpair], result.D_m)
        if "edges" in panels:
            ax = axes[panels.index("edges")]
            d3 = pairwise_distances_3d(pos)
            de = np.stack([d3[:, i, j] for i, j in edges], axis=1) if edges else np.zeros((len(k), 0))
            if many or len(edges) > 2 * MANY_AGENTS:
                ax.plot(k, de, color="0.75", lw=0.4)
                ax.plot(k, de.max(axis=1), color="k", lw=1.8, label="max over edges")
            elif edges:
                for e, (i, j) in enumerate(edges):
                    p = int(np.flatnonzero((iu[0] == i) & (iu[1] == j))[0])
                    ax.plot(k, de[:, e], lw=1.4, color=palette[p], label=f"{ids[i]}-{ids[j]}")
            else:
                ax.text(0.5, 0.5, "no graph edges", transform=ax.transAxes, ha="center", color="0.4")
            _limit_line(ax, result.E_m, "E", "tab:purple", "-.")
            ax.set_title("connectivity: 3D length of each graph edge")
            _finish_panel(ax, "3D edge\nlength (m)", [de], result.E_m)
        if "obstacles" in panels:
            ax = axes[panels.index("obstacles")]
            colors = agent_colors(n)
            styles = ["--", ":", "-.", (0, (5, 1, 1, 1, 1, 1))]
            for m, ob in enumerate(result.obstacles):
                name = f"obstacle {m}" if len(result.obstacles) > 1 else "obstacle"
                ls = styles[m % len(styles)]
                if many:
                    ax.plot(k, clear[:, :, m].min(axis=1), color="k", ls=ls, lw=1.6, label=f"min to {name}")
                else:
                    for i in range(n):
                        ax.plot(k, clear[:, i, m], color=colors[i], ls=ls, lw=1.3,
                                label=f"{ids[i]} to {name}")
            _limit_line(ax, result.D_m, "D", "red", "-")
            ax.set_title("clearance to obstacle surfaces")
            _finish_panel(ax, "horizontal\nclearance (m)", [clear], result.D_m)
        axes[-1].set_xlim(k[0], max(k[-1], 1))
        _iteration_label(axes[-1], result.T_s)
        return _save(fig, path)


def plot_inputs(result: TrialResult, path: str | Path,
                u_min: Sequence[float] | None = None, u_max: Sequence[float] | None = None) -> Path:
    """Velocity commands u_x, u_y, u_z (m/s) per iteration, one stacked subplot each.

    u_min / u_max: optional (3,) input bounds (m/s), drawn as dashed black lines.
    """
    u = np.asarray(result.commands_m_s)
    n = u.shape[1]
    k = np.arange(u.shape[0] + 1 if u.shape[0] else 0)
    colors = agent_colors(n)
    lw = 1.2 if n <= MANY_AGENTS else 0.6
    with _figure(3, (9.0, 7.0), sharex=True) as (fig, axes):
        for a, (ax, name) in enumerate(zip(axes, ("u_x", "u_y", "u_z"))):
            for i in range(n):
                # u(k) holds from k to k+1: repeat the last command so it spans [K-1, K].
                ui = np.append(u[:, i, a], u[-1, i, a]) if u.shape[0] else u[:, i, a]
                ax.plot(k, ui, drawstyle="steps-post" if n <= MANY_AGENTS else "default",
                        color=colors[i], lw=lw, label=str(result.ids[i]) if a == 0 else None)
            for bound, lab in ((u_min, "bounds"), (u_max, None)):
                if bound is not None:
                    ax.axhline(float(bound[a]), color="k", ls="--", lw=1.0, label=lab if a == 0 else None)
            _mark_reached(ax, result, legend=a == 0)
            ax.set_ylabel(f"${name[0]}_{name[2]}$ (m/s)")
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlim(0, max(u.shape[0], 1))
        _iteration_label(axes[-1], result.T_s)
        axes[0].set_title(f"{result.mission}: velocity commands")
        if n <= 2 * MANY_AGENTS:
            _legend_outside(axes[0], len(axes[0].get_legend_handles_labels()[1]))
        return _save(fig, path)


def plot_formation_error(result: TrialResult, path: str | Path) -> Path:
    """Formation error (m, largest distance between virtual agents) per iteration, log y.

    The tolerance is a dashed red line. Exact zeros are floored so the log axis works;
    an error that is zero throughout (a single agent) is drawn on a linear axis.
    """
    err = np.asarray(result.formation_error_m, dtype=float)
    k = np.arange(err.shape[0])
    with _figure(1, (8.0, 4.0)) as (fig, (ax,)):
        positive = err[err > 0]
        if positive.size:
            floor = min(positive.min(), result.tolerance_m) * 0.5
            ax.semilogy(k, np.maximum(err, floor), color="tab:blue", lw=1.6, label="formation error")
        else:
            ax.plot(k, err, color="tab:blue", lw=1.6, label="formation error")
            ax.set_ylim(0.0, 1.5 * result.tolerance_m)
        ax.axhline(result.tolerance_m, color="red", ls="--", lw=1.2,
                   label=f"tolerance = {result.tolerance_m:g} m")
        _mark_reached(ax, result)
        ax.set_xlim(0, max(k[-1], 1))
        ax.grid(True, which="major", alpha=0.3)
        ax.grid(True, which="minor", alpha=0.1)
        ax.set_ylabel("formation error (m)")
        _iteration_label(ax, result.T_s)
        ax.set_title(f"{result.mission}: formation error")
        ax.legend(loc="best")
        return _save(fig, path)


def write_trial_plots(result: TrialResult, out_dir: str | Path,
                      u_min: Sequence[float] | None = None,
                      u_max: Sequence[float] | None = None) -> list[Path]:
    """Write paths.png, distances.png, inputs.png and formation_error.png into out_dir.

    out_dir is created if missing. u_min / u_max: optional (3,) input bounds (m/s).
    Returns the four paths in that order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_paths(result, out / "paths.png"),
        plot_distances(result, out / "distances.png"),
        plot_inputs(result, out / "inputs.png", u_min=u_min, u_max=u_max),
        plot_formation_error(result, out / "formation_error.png"),
    ]
