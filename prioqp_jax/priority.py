"""Priority stacks -> the prioritization matrix K, schedules over time, task masks.

A stack is a sequence of *levels* (groups of task indices), highest priority first. For
every task i in a level and every task j in the next lower level, K gets the row

    l e_j - e_i        so that   (K delta)_r >= 0   <=>   delta_i <= l delta_j,

i.e. task i may be relaxed at most l times as much as task j (0 < l < 1). Tasks in no
level get no priority rows.

K is stored as two 0/1 selector matrices, K = l * lower - upper, so that l stays a traced
(and differentiable) scalar. A `PrioritySchedule` holds S stacks padded to one row count R
plus the times at which each starts: the stack in force is looked up from traced data, so
a switch never recompiles.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jnp.ndarray
Levels = Sequence[Sequence[int]]


def check_levels(levels: Levels, num_tasks: int) -> list[list[int]]:
    """``levels`` (highest priority first) as lists of ints, or a ``ValueError`` naming what
    is wrong: a task in two levels, an index outside ``[0, num_tasks)``, an empty level."""
    if isinstance(num_tasks, bool) or not hasattr(num_tasks, "__index__") or num_tasks < 1:
        raise ValueError(f"num_tasks must be a positive integer, got {num_tasks!r}")
    num_tasks = int(num_tasks)
    if isinstance(levels, np.ndarray):
        levels = levels.tolist()  # e.g. np.array([[0], [1]]): one task per level
    if isinstance(levels, (str, bytes)) or not isinstance(levels, Sequence):
        raise ValueError(f"levels must be a sequence of groups of task indices, got {levels!r}")
    checked: list[list[int]] = []
    seen: dict[int, int] = {}
    for k, level in enumerate(levels):
        if isinstance(level, (int, np.integer)):
            level = [level]  # a bare index is a level of one task
        if isinstance(level, (str, bytes)) or not isinstance(level, (Sequence, np.ndarray)):
            raise ValueError(f"levels[{k}] must be a task index or a group of task indices, "
                             f"got {level!r}")
        level = list(level)
        if not level:
            raise ValueError(f"levels[{k}] is empty: every priority level needs a task")
        for i in level:
            if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
                raise ValueError(f"levels[{k}] holds {i!r}, which is not a task index")
            if not 0 <= i < num_tasks:
                raise ValueError(
                    f"levels[{k}] holds task index {i}, out of range for {num_tasks} tasks"
                )
            if i in seen:
                raise ValueError(f"task {i} appears in two levels ({seen[i]} and {k})")
            seen[i] = k
        checked.append([int(i) for i in level])
    return checked


def check_l(l) -> float:
    """The priority ratio ``l`` as a float in (0, 1), or a ``ValueError``."""
    try:
        l = float(l)
    except (TypeError, ValueError):
        raise ValueError(f"l must be a number in (0, 1), got {l!r}") from None
    if not 0.0 < l < 1.0:
        raise ValueError(f"l must be in (0, 1) (open interval), got {l}")
    return l


def priority_selectors(levels: Levels, num_tasks: int) -> tuple[np.ndarray, np.ndarray]:
    """The 0/1 selectors (upper, lower), each (R, num_tasks), with K = l lower - upper.

    Row r pairs task i (upper[r, i] = 1) of one level with task j (lower[r, j] = 1) of the
    next lower level; rows are ordered by level, then i, then j.
    """
    levels = check_levels(levels, num_tasks)
    rows = [(i, j) for hi, lo in zip(levels, levels[1:], strict=False) for i in hi for j in lo]
    upper = np.zeros((len(rows), num_tasks))
    lower = np.zeros((len(rows), num_tasks))
    for r, (i, j) in enumerate(rows):
        upper[r, i] = 1.0
        lower[r, j] = 1.0
    return upper, lower


def priority_matrix(levels: Levels, num_tasks: int, l: float) -> np.ndarray:
    """The prioritization matrix K (R, num_tasks) of a stack; `K @ delta >= 0` enforces it.

    Args:
        levels: groups of task indices, highest priority first, e.g. [[1, 2, 3], [0]]
            for "T2, T3, T4 above T1" (0-based indices).
        num_tasks: M, the number of tasks (columns of K).
        l: the slack ratio, 0 < l < 1: task i above j means delta_i <= l delta_j.

    Returns:
        K with one row l e_j - e_i per (i in a level, j in the next lower level); zero rows
        if there is a single level.

    Raises:
        ValueError: a task in two levels, an index out of range, an empty level, or l
            outside (0, 1).
    """
    l = check_l(l)
    upper, lower = priority_selectors(levels, num_tasks)
    return l * lower - upper


@struct.dataclass
class PrioritySchedule:
    """Piecewise-constant priority stacks over time, as traced data.

    Stack s is in force for start_times[s] <= t < start_times[s+1]. Each stack's rows are
    padded with zero rows to R, so all stacks share one shape.

    Attributes:
        start_times: (S,) increasing start times, start_times[0] <= every t simulated.
        upper: (S, R, M) selector of the higher-priority task of each row.
        lower: (S, R, M) selector of the lower-priority task of each row.
        task_mask: (S, M) 1 where a task is active in stack s, 0 where it is removed.
        l: scalar slack ratio, shared by all rows.
    """

    start_times: Array
    upper: Array
    lower: Array
    task_mask: Array
    l: Array

    @property
    def num_stacks(self) -> int:
        return self.start_times.shape[-1]

    @property
    def num_rows(self) -> int:
        return self.upper.shape[-2]

    @property
    def num_tasks(self) -> int:
        return self.upper.shape[-1]

    def index_at(self, t: Array) -> Array:
        """Index of the stack in force at time t (int scalar)."""
        s = jnp.searchsorted(self.start_times, t, side="right") - 1
        return jnp.clip(s, 0, self.num_stacks - 1)

    def at(self, t: Array) -> tuple[Array, Array]:
        """(K (R, M), task_mask (M,)) in force at time t.

        Rows that touch a removed task are zeroed: a removed task's slack must not be
        dragged by priorities it no longer takes part in.
        """
        s = self.index_at(t)
        upper, lower, mask = self.upper[s], self.lower[s], self.task_mask[s]
        row_alive = (upper @ mask) * (lower @ mask)
        K = (self.l * lower - upper) * row_alive[:, None]
        return K, mask


def make_schedule(
    stacks: Sequence[tuple[float, Levels]],
    num_tasks: int,
    l: float,
    *,
    num_rows: int | None = None,
    task_masks: Sequence[Sequence[float]] | None = None,
    dtype=jnp.float32,
) -> PrioritySchedule:
    """Build a `PrioritySchedule` from [(start_time, levels), ...].

    Args:
        stacks: (start time, levels) pairs with strictly increasing start times.
        num_tasks: M.
        l: slack ratio in (0, 1).
        num_rows: pad every stack to this many rows (default: the largest stack's count;
            give a larger value to batch schedules of different stacks together).
        task_masks: optional (S, M) 0/1 masks, one per stack; default all tasks active.
        dtype: float dtype of the arrays.

    Raises:
        ValueError: on any malformed stack, non-increasing times, bad masks, or a stack
            with more rows than `num_rows`.
    """
    l = check_l(l)
    if isinstance(stacks, (str, bytes)) or not isinstance(stacks, Sequence) or not stacks:
        raise ValueError("stacks must be a non-empty sequence of (start_time, levels) pairs")
    times, uppers, lowers = [], [], []
    for s, entry in enumerate(stacks):
        try:
            t, levels = entry
        except (TypeError, ValueError):
            raise ValueError(f"stacks[{s}] must be a (start_time, levels) pair") from None
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"stacks[{s}] start time must be a number, got {t!r}") from None
        if not np.isfinite(t) or (times and t <= times[-1]):
            raise ValueError(f"stacks[{s}] start time {t} must be finite and after the previous")
        upper, lower = priority_selectors(levels, num_tasks)
        times.append(t)
        uppers.append(upper)
        lowers.append(lower)
    widest = max(u.shape[0] for u in uppers)
    R = widest if num_rows is None else int(num_rows)
    if R < widest:
        raise ValueError(f"num_rows={num_rows} is smaller than the widest stack ({widest} rows)")
    R = max(R, 1)  # keep a (zero) row so shapes are never empty

    def pad(a):
        return np.concatenate([a, np.zeros((R - a.shape[0], num_tasks))], axis=0)

    if task_masks is None:
        masks = np.ones((len(stacks), num_tasks))
    else:
        masks = np.asarray(task_masks, dtype=float)
        if masks.shape != (len(stacks), num_tasks):
            raise ValueError(
                f"task_masks must have shape ({len(stacks)}, {num_tasks}), got {masks.shape}"
            )
        if not np.all((masks == 0) | (masks == 1)):
            raise ValueError("task_masks must hold only 0 and 1")
    return PrioritySchedule(
        start_times=jnp.asarray(times, dtype=dtype),
        upper=jnp.asarray(np.stack([pad(u) for u in uppers]), dtype=dtype),
        lower=jnp.asarray(np.stack([pad(w) for w in lowers]), dtype=dtype),
        task_mask=jnp.asarray(masks, dtype=dtype),
        l=jnp.asarray(l, dtype=dtype),
    )


def constant_schedule(levels: Levels, num_tasks: int, l: float, **kwargs) -> PrioritySchedule:
    """A schedule holding one stack for all time."""
    return make_schedule([(0.0, levels)], num_tasks, l, **kwargs)
