"""The paper's figures (matplotlib, Agg backend: files, never windows).

`value_curves` and the GIF `animate` are the scenario figures' (`prioqp_jax.scenario.figures`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.scenario.figures import animate, snapshots, value_curves  # noqa: E402, F401

#: Snapshot times of the paper's Fig. 2.
FIG2_TIMES = (0, 5, 10, 15, 19, 23, 27, 30, 34, 38, 42, 45)


def hexagon_snapshots(result: dict, path: str | Path, times: Sequence[float] = FIG2_TIMES):
    """The paper's Fig. 2: `prioqp_jax.scenario.figures.snapshots` at its twelve times."""
    snapshots(result, path, times)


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
