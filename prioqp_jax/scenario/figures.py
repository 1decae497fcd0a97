"""Figures of a scenario run (matplotlib, Agg backend: files, never windows).

    snapshots(result, "run_snapshots.png")      robots, formation edges, goals at a few times
    value_curves(result, "run_values.png")      J_i(t) with the stacks and their switches
    animate(result, "run.gif", fps=20)          the run as a GIF: trails, goals, graph, stack

`result` is what `prioqp_jax.scenario.run_scenario` returns (and `prioqp run` writes).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def default_times(result: dict, count: int = 8) -> list[float]:
    """`count` snapshot times: evenly spaced over the run, the switches among them."""
    t_end = float(result["t"][-1])
    times = set(np.round(np.linspace(0.0, t_end, count), 6).tolist())
    times |= set(result.get("switch_times", []))
    return sorted(times)


def _edges(result: dict) -> list[tuple[int, int]]:
    """The formation edges to draw: the result's outlines, else every edge of W."""
    if result.get("edges") is not None:
        return [tuple(e) for e in result["edges"]]
    W = np.asarray(result["W"])
    return [(i, j) for i in range(len(W)) for j in range(i + 1, len(W)) if W[i, j] > 0]


def _stack_label(stack: dict) -> str:
    names = stack.get("names") or [[f"T{i + 1}" for i in lv] for lv in stack["levels"]]
    return " > ".join(",".join(lv) for lv in names)


def _limits(pos: np.ndarray, goals: np.ndarray, pad: float = 0.5):
    pts = pos.reshape(-1, 2) if goals.size == 0 else np.concatenate(
        [pos.reshape(-1, 2), goals.reshape(-1, 2)])
    return pts.min(axis=0) - pad, pts.max(axis=0) + pad


def _goal_labels(result: dict, goals: np.ndarray) -> list[str]:
    robots = result.get("goal_robots") or list(range(1, len(goals) + 1))
    return [str(r) for r in robots]


def snapshots(result: dict, path: str | Path, times: Sequence[float] | None = None):
    """A grid of snapshots (like the paper's Fig. 2): robots (gray, numbered), formation
    edges (blue), goals (red, numbered by their robot).

    Args:
        result: a run's result (t, positions, goals, W, ...).
        path: PNG file to write.
        times: snapshot times in seconds (nearest recorded frame); default `default_times`.
    """
    t = np.asarray(result["t"])
    pos = np.asarray(result["positions"])
    goals = np.asarray(result["goals"], float).reshape(-1, 2)
    edges = _edges(result)
    labels = _goal_labels(result, goals)
    times = default_times(result) if times is None else list(times)
    lo, hi = _limits(pos, goals)
    cols = 4
    rows = int(np.ceil(len(times) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, ts in zip(axes.flat, times, strict=False):
        k = int(np.argmin(np.abs(t - ts)))
        p = pos[k]
        for i, j in edges:
            ax.plot(*zip(p[i], p[j], strict=True), color="tab:blue", lw=1.0, zorder=1)
        if len(goals):
            ax.scatter(*goals.T, color="tab:red", s=30, zorder=2)
        for lab, gp in zip(labels, goals, strict=True):
            ax.annotate(lab, gp, textcoords="offset points", xytext=(4, 4),
                        color="tab:red", fontsize=8)
        ax.scatter(*p.T, color="0.45", s=40, zorder=3, edgecolors="k", linewidths=0.5)
        for r, rp in enumerate(p):
            ax.annotate(str(r + 1), rp, textcoords="offset points", xytext=(-9, 4), fontsize=7)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"t = {t[k]:.0f} s", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes.flat[len(times):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def value_curves(result: dict, path: str | Path):
    """J_i(t) of every task (log scale) with the priority switches marked."""
    t = np.asarray(result["t"])
    J = np.asarray(result["J"])
    names = result.get("task_names") or [f"T{i + 1}" for i in range(J.shape[1])]
    fig, ax = plt.subplots(figsize=(9, 3.8))
    floor = 1e-8
    for i in range(J.shape[1]):
        ax.semilogy(t, np.maximum(J[:, i], floor), label=names[i], lw=1.5)
    for s in result.get("switch_times", []):
        ax.axvline(s, color="k", ls="--", lw=0.8)
    stacks = result.get("stacks")
    if stacks:
        bounds = [st["start"] for st in stacks] + [float(t[-1])]
        for st, a, b in zip(stacks, bounds, bounds[1:], strict=False):
            ax.text((a + b) / 2, 1.02, _stack_label(st),
                    transform=ax.get_xaxis_transform(), ha="center", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J_i(x(t))")
    ax.set_ylim(bottom=floor)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animate(result: dict, path: str | Path, fps: float = 20, max_frames: int = 200,
            trail_s: float = 5.0, progress: bool = True):
    """Write the run as an animated GIF (matplotlib's PillowWriter).

    Each frame: the robots (numbered) with their trails over the last `trail_s` seconds,
    the goals, the formation graph, and in the title the time and the active stack.

    Args:
        result: a run's result.
        path: the .gif file to write.
        fps: frames per second of the GIF.
        max_frames: the recorded frames are subsampled evenly to at most this many.
        trail_s: length of the trails in seconds.
        progress: a tqdm progress bar while frames render.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    t = np.asarray(result["t"])
    pos = np.asarray(result["positions"])
    goals = np.asarray(result["goals"], float).reshape(-1, 2)
    edges = _edges(result)
    stacks = result.get("stacks") or []
    starts = np.asarray([s["start"] for s in stacks]) if stacks else np.zeros(1)
    frames = np.unique(np.linspace(0, len(t) - 1, min(max_frames, len(t))).round().astype(int))
    dt_frame = float(t[1] - t[0]) if len(t) > 1 else 1.0
    trail = max(1, int(round(trail_s / dt_frame)))
    lo, hi = _limits(pos, goals)

    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    if len(goals):
        ax.scatter(*goals.T, color="tab:red", marker="x", s=50, zorder=2)
        for lab, gp in zip(_goal_labels(result, goals), goals, strict=True):
            ax.annotate(lab, gp, textcoords="offset points", xytext=(4, 4),
                        color="tab:red", fontsize=8)
    edge_lines = [ax.plot([], [], color="tab:blue", lw=1.0, zorder=1)[0] for _ in edges]
    trails = [ax.plot([], [], color="0.6", lw=0.8, zorder=1)[0] for _ in range(pos.shape[1])]
    dots = ax.scatter(*pos[0].T, color="0.45", s=40, zorder=3, edgecolors="k",
                      linewidths=0.5)
    labels = [ax.annotate(str(r + 1), pos[0, r], textcoords="offset points",
                          xytext=(-9, 4), fontsize=7) for r in range(pos.shape[1])]
    title = ax.set_title("", fontsize=8)
    fig.tight_layout()

    def draw(k):
        p = pos[k]
        for line, (i, j) in zip(edge_lines, edges, strict=True):
            line.set_data([p[i, 0], p[j, 0]], [p[i, 1], p[j, 1]])
        past = pos[max(0, k - trail): k + 1]
        for r, line in enumerate(trails):
            line.set_data(past[:, r, 0], past[:, r, 1])
        dots.set_offsets(p)
        for r, lab in enumerate(labels):
            lab.xy = p[r]
        stack = ""
        if stacks:
            s = int(np.searchsorted(starts, t[k] + 1e-9, side="right") - 1)
            stack = "   " + _stack_label(stacks[max(s, 0)])
        title.set_text(f"{result.get('name', '')}  t = {t[k]:.1f} s{stack}")
        return (*edge_lines, *trails, dots, *labels, title)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(frames), desc="animation", unit="frame")
    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    try:
        anim.save(str(path), writer=PillowWriter(fps=fps),
                  progress_callback=(lambda i, n: bar.update(1)) if bar else None)
    finally:
        if bar is not None:
            bar.close()
        plt.close(fig)
