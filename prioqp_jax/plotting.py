"""Matplotlib figures (Agg backend: files, never windows)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: Snapshot times of the paper's Fig. 2.
FIG2_TIMES = (0, 5, 10, 15, 19, 23, 27, 30, 34, 38, 42, 45)


def hexagon_snapshots(result: dict, path: str | Path, times: Sequence[float] = FIG2_TIMES):
    """A grid of snapshots like Fig. 2: robots (gray), formation edges (blue), goals (red).

    Args:
        result: the dict written to hexagon.json (t, positions, goals, W, ...).
        path: PNG file to write.
        times: snapshot times in seconds (nearest recorded frame is drawn).
    """
    t = np.asarray(result["t"])
    pos = np.asarray(result["positions"])
    goals = np.asarray(result["goals"])
    W = np.asarray(result["W"])
    edges = [(i, j) for i in range(len(W)) for j in range(i + 1, len(W)) if W[i, j] > 0]
    pad = 0.5
    lo = np.minimum(pos.min(axis=(0, 1)), goals.min(axis=0)) - pad
    hi = np.maximum(pos.max(axis=(0, 1)), goals.max(axis=0)) + pad
    cols = 4
    rows = int(np.ceil(len(times) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, ts in zip(axes.flat, times, strict=False):
        k = int(np.argmin(np.abs(t - ts)))
        p = pos[k]
        for i, j in edges:
            ax.plot(*zip(p[i], p[j], strict=True), color="tab:blue", lw=1.0, zorder=1)
        ax.scatter(*goals.T, color="tab:red", s=30, zorder=2)
        for g, gp in enumerate(goals):
            ax.annotate(str(g + 1), gp, textcoords="offset points", xytext=(4, 4),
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
            label = " > ".join(",".join(f"T{i + 1}" for i in lv) for lv in st["levels"])
            ax.text((a + b) / 2, 1.02, label, transform=ax.get_xaxis_transform(),
                    ha="center", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J_i(x(t))")
    ax.set_ylim(bottom=floor)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare_errors(result: dict, path: str | Path):
    """One panel per prioritization scheme: every task's error over time (log scale).

    Args:
        result: the dict written to compare.json (schemes -> t, errors; phases; tol).
        path: PNG file to write.
    """
    schemes = list(result["schemes"])
    names = result.get("task_names") or [f"T{i + 1}" for i in range(4)]
    fig, axes = plt.subplots(len(schemes), 1, figsize=(9, 2.6 * len(schemes)), sharex=True,
                             squeeze=False)
    floor = 1e-4
    for ax, s in zip(axes[:, 0], schemes, strict=True):
        r = result["schemes"][s]
        t, err = np.asarray(r["t"]), np.asarray(r["errors"])
        for i in range(err.shape[1]):
            ax.semilogy(t, np.maximum(err[:, i], floor), label=names[i], lw=1.4)
        ax.axhline(result["tol"], color="0.5", ls=":", lw=0.8)
        for ph in result["phases"][1:]:
            ax.axvline(ph["start"], color="k", ls="--", lw=0.8)
        ax.set_ylabel("error")
        ax.set_title(s, fontsize=9, loc="left")
        ax.set_ylim(floor, 10)
        ax.grid(alpha=0.3, which="both")
    for ph in result["phases"]:
        label = " > ".join(",".join(f"T{i + 1}" for i in lv) for lv in ph["levels"])
        axes[0, 0].text((ph["start"] + ph["end"]) / 2, 1.08, label, ha="center", fontsize=8,
                        transform=axes[0, 0].get_xaxis_transform())
    axes[0, 0].legend(fontsize=7, loc="lower left", ncol=2)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
