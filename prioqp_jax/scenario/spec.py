"""Scenario files: a team, its tasks and their priority schedule, read from TOML and checked.

`load_scenario(path)` reads a file into a `ScenarioSpec`, or raises `ScenarioError` (a
`ValueError`) with one line naming the key and what was expected, before anything is
computed. The keys (robots are numbered from 1 in files, as in the paper):

    name, description, seed          name (names the output files: letters, digits, . _ -),
                                     free text, and the seed of the file's random draws (0)
    [robots]  count                  N >= 1
              model                  "single-integrator" (default) or "unicycle"
              positions              [[x, y], ...] (N of them), or a draw
                                     {random = [[lo_x, lo_y], [hi_x, hi_y]], min_separation = d}
              headings               unicycles' initial headings [N] (rad, default 0)
              speed_limit            per-component speed bound (default 0.5)
              ell, omega_max         unicycles: virtual-point offset (0.1), turn-rate bound
    [[tasks]] name                   unique; stacks refer to tasks by it
              type                   "formation" or "go-to-goal"
              description            free text shown in figures (optional)
              value_function         "analytic" (default), "learned" (the shipped network
                                     where one fits), or the path of a checkpoint written by
                                     `prioqp train` (relative to the file)
              formation: shape       "hexagon" (the paper's W), "line" or "polygon", with
                                     side (default 1) and robots (default all, in order);
                                     or edges = [[i, j, length], ...]
              go-to-goal: robot, goal  robot index, goal [x, y] or {random = [[lo], [hi]]}
    [[schedule]] t                   start time (s); the first is 0
              stack                  levels of task names, highest first, e.g.
                                     [["goal-1", "goal-2"], ["formation"]]; tasks in no
                                     level are off during that phase (added or removed);
                                     or {random = [names...], min_levels = 2}
    [controller] kappa, l            slack weight (10) and priority ratio (1e-3): numbers or
                                     {random = [lo, hi], log = true}
              safety_radius          pairwise CBF radius (default off), safety_gamma (5)
              qp_tol                 what a SOLVED step promises (default: the dtype's)
    [simulation] dt                  step (s, default 1e-3), must divide every switch time
              horizon                duration (s), a multiple of dt
              record_every           steps between frames (default 50), divides the steps
              dtype                  "float64" (default) or "float32"

Every `{random = ...}` value is drawn per team: once (with `seed`) by `prioqp run`, once per
team by `prioqp montecarlo --scenario`.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from prioqp_jax.safety import min_pair_distance

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROBOT_MODELS = ("single-integrator", "unicycle")
TASK_TYPES = ("formation", "go-to-goal")
SHAPES = ("hexagon", "line", "polygon")
DTYPES = ("float64", "float32")
#: Largest team a file may describe (the QP grows with N^2 pair rows under a safety radius).
MAX_ROBOTS = 256


class ScenarioError(ValueError):
    """A scenario file that cannot be run: one line naming the key and what was expected."""


# --------------------------------------------------------------------------- values




@dataclass(frozen=True)
class Uniform:
    """A value drawn per team: uniform in [low, high] (elementwise), log-uniform if `log`."""

    low: np.ndarray
    high: np.ndarray
    log: bool = False

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        if self.log:
            return np.exp(rng.uniform(np.log(lo), np.log(hi)))
        return rng.uniform(lo, hi)


@dataclass(frozen=True)
class PositionDraw:
    """N positions uniform in the box [low, high], redrawn until every pair is at least
    `min_separation` apart."""

    low: np.ndarray
    high: np.ndarray
    min_separation: float = 0.0

    def draw(self, rng: np.random.Generator, count: int) -> np.ndarray:
        for _ in range(10_000):
            p = rng.uniform(self.low, self.high, (count, 2))
            if count < 2 or float(min_pair_distance(p)) >= self.min_separation:
                return p
        raise ScenarioError(
            f"robots.positions: no draw of {count} robots {self.min_separation} apart in "
            f"the box {self.low.tolist()}..{self.high.tolist()} after 10000 tries"
        )


@dataclass(frozen=True)
class StackDraw:
    """A random ordered partition of `tasks` (indices) into at least `min_levels` levels."""

    tasks: tuple[int, ...]
    min_levels: int = 2

    def draw(self, rng: np.random.Generator) -> tuple[tuple[int, ...], ...]:
        k = len(self.tasks)
        while True:
            labels = rng.integers(0, k, k)  # level of each task, then compacted
            used = np.unique(labels)
            if len(used) >= self.min_levels:
                order = rng.permutation(used)
                return tuple(tuple(int(self.tasks[i]) for i in np.flatnonzero(labels == u))
                             for u in order)


# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class RobotsSpec:
    count: int
    model: str
    positions: np.ndarray | PositionDraw  # (N, 2)
    headings: np.ndarray  # (N,)
    speed_limit: float
    ell: float
    omega_max: float | None

    @property
    def turn_rate_limit(self) -> float:
        """Unicycles' turn-rate bound: omega_max, default speed_limit / ell (the virtual
        point then moves sideways as fast as forwards)."""
        return self.speed_limit / self.ell if self.omega_max is None else self.omega_max


@dataclass(frozen=True)
class TaskSpec:
    """One task. `W` (N, N) for formations (0 = no edge), `shape` its realisation (N, 2)
    when known (named shapes; NaN rows for robots outside the formation); `robot` (0-based)
    and `goal` for go-to-goal. `value_function` is "analytic", "learned" or a Path."""

    name: str
    type: str
    description: str
    value_function: str | Path
    W: np.ndarray | None = None
    shape: np.ndarray | None = None
    edges: tuple[tuple[int, int], ...] = ()  # drawn in figures (0-based pairs)
    robot: int | None = None
    goal: np.ndarray | Uniform | None = None

    @property
    def label(self) -> str:
        return f"{self.name} {self.description}".strip()


@dataclass(frozen=True)
class PhaseSpec:
    t: float
    stack: tuple[tuple[int, ...], ...] | StackDraw  # levels of task indices


@dataclass(frozen=True)
class ControllerSpec:
    kappa: float | Uniform
    l: float | Uniform
    safety_radius: float | None
    safety_gamma: float
    qp_tol: float | None


@dataclass(frozen=True)
class SimulationSpec:
    dt: float
    horizon: float
    record_every: int
    dtype: str

    @property
    def num_steps(self) -> int:
        return round(self.horizon / self.dt)


@dataclass(frozen=True)
class ScenarioSpec:
    """A checked scenario file (see the module docstring for the keys)."""

    name: str
    description: str
    seed: int
    robots: RobotsSpec
    tasks: tuple[TaskSpec, ...]
    schedule: tuple[PhaseSpec, ...]
    controller: ControllerSpec
    simulation: SimulationSpec
    origin: str = field(default="scenario", compare=False)  # the file, for messages

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    @property
    def switch_times(self) -> tuple[float, ...]:
        return tuple(p.t for p in self.schedule[1:])

    @property
    def phase_ends(self) -> tuple[float, ...]:
        return self.switch_times + (self.simulation.horizon,)

    @property
    def phase_end_steps(self) -> tuple[int, ...]:
        return tuple(round(t / self.simulation.dt) for t in self.phase_ends)

    @property
    def is_random(self) -> bool:
        """Whether anything is drawn per team."""
        return (isinstance(self.robots.positions, PositionDraw)
                or any(isinstance(t.goal, Uniform) for t in self.tasks)
                or any(isinstance(p.stack, StackDraw) for p in self.schedule)
                or isinstance(self.controller.kappa, Uniform)
                or isinstance(self.controller.l, Uniform))

    @property
    def switch_record_every(self) -> int:
        """The largest divisor of record_every at which every phase end is a frame."""
        return math.gcd(self.simulation.record_every, *self.phase_end_steps)

    def with_changes(self, **sections) -> ScenarioSpec:
        """A copy with fields of sections replaced, e.g. ``controller={"kappa": 5.0}``,
        checked again like a file (`check_spec`)."""
        kw = {}
        for name, changes in sections.items():
            kw[name] = replace(getattr(self, name), **changes) if isinstance(changes, dict) \
                else changes
        return check_spec(replace(self, **kw), self.origin)


# --------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to one TOML table with key paths in the errors."""

    def __init__(self, table, where: str, origin: str):
        if not isinstance(table, dict):
            raise ScenarioError(f"{origin}: {where or 'the file'} must be a table, "
                                f"got {_kind(table)}")
        self.table, self.where, self.origin = table, where, origin
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def fail(self, k: str, expected: str, got=None):
        got_s = "" if got is None else f", got {_show(got)}"
        raise ScenarioError(f"{self.origin}: key '{self.key(k)}': expected {expected}{got_s}")

    def has(self, k: str) -> bool:
        return k in self.table

    def raw(self, k: str, default=...):
        self.used.add(k)
        if k not in self.table:
            if default is ...:
                raise ScenarioError(f"{self.origin}: missing key '{self.key(k)}'")
            return default
        return self.table[k]

    def number(self, k, default=..., lo=None, hi=None, lo_open=False, what="a number"):
        v = self.raw(k, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(k, what, v)
        v = float(v)
        if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
            self.fail(k, what, v)
        return v

    def integer(self, k, default=..., lo=None, hi=None, what="an integer"):
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(k, what, v)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            self.fail(k, what, v)
        return int(v)

    def string(self, k, default=..., choices=None):
        v = self.raw(k, default)
        if not isinstance(v, str) or (choices is not None and v not in choices):
            self.fail(k, "a string" if choices is None else
                      "one of " + ", ".join(f'"{c}"' for c in choices), v)
        return v

    def done(self, allowed):
        unknown = sorted(set(self.table) - set(allowed))
        if unknown:
            raise ScenarioError(
                f"{self.origin}: unknown key '{self.key(unknown[0])}' (expected one of "
                f"{', '.join(sorted(allowed))})")


def _kind(v) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(
        type(v), "a number" if isinstance(v, (int, float)) else type(v).__name__)


def _show(v) -> str:
    s = repr(v) if not isinstance(v, dict) else "a table"
    return s if len(s) <= 60 else s[:57] + "..."


def _vector(r: _Reader, k: str, v, n: int, what: str) -> np.ndarray:
    a = _numeric_array(v)
    if a is None or a.shape != (n,):
        r.fail(k, what, v)
    return a


def _numeric_array(v):
    try:
        if isinstance(v, bool) or _has_non_number(v):
            return None
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _has_non_number(v) -> bool:
    if isinstance(v, list):
        return any(_has_non_number(e) for e in v)
    return isinstance(v, bool) or not isinstance(v, (int, float))


def _random_box(r: _Reader, k: str, v, n: int) -> Uniform:
    """{random = [[lo...], [hi...]]} with n components."""
    sub = _Reader(v, r.key(k), r.origin)
    box = _numeric_array(sub.raw("random"))
    if box is None or box.shape != (2, n) or np.any(box[0] > box[1]):
        sub.fail("random", f"[[{n} lows], [{n} highs]] with low <= high", sub.table["random"])
    sub.done({"random"})
    return Uniform(box[0], box[1])


def _scalar_or_random(r: _Reader, k: str, default, lo, hi, what) -> float | Uniform:
    v = r.raw(k, default)
    if isinstance(v, dict):
        sub = _Reader(v, r.key(k), r.origin)
        rng = _numeric_array(sub.raw("random"))
        log = sub.raw("log", False)
        if not isinstance(log, bool):
            sub.fail("log", "true or false", log)
        if rng is None or rng.shape != (2,) or not (lo <= rng[0] <= rng[1] <= hi) \
                or (log and rng[0] <= 0):
            sub.fail("random", f"[low, high] with {what}", sub.table["random"])
        sub.done({"random", "log"})
        return Uniform(rng[0], rng[1], log)
    return r.number(k, default, lo=lo, hi=hi, lo_open=True, what=what)


def _formation_W(r: _Reader, n: int):
    """(W (n, n), realisation (n, 2) or None, the edges to draw) from shape/side/robots
    or edges. Named shapes constrain every pair (rigid) but draw their outline."""
    from prioqp_jax.tasks import hexagon_positions, hexagon_weights

    if r.has("shape") == r.has("edges"):
        raise ScenarioError(f"{r.origin}: {r.where}: a formation needs exactly one of "
                            f"'shape' or 'edges'")
    W = np.zeros((n, n))
    if r.has("edges"):
        edges = r.raw("edges")
        if not isinstance(edges, list) or not edges:
            r.fail("edges", "a non-empty array of [i, j, length] (robots from 1)", edges)
        for e in edges:
            ok = (isinstance(e, list) and len(e) == 3 and all(
                isinstance(i, int) and not isinstance(i, bool) for i in e[:2])
                and not isinstance(e[2], bool) and isinstance(e[2], (int, float)))
            if not ok or not (1 <= e[0] <= n and 1 <= e[1] <= n) or e[0] == e[1] \
                    or not (math.isfinite(e[2]) and e[2] > 0):
                r.fail("edges", f"[i, j, length] with robots i != j in 1..{n} and a positive "
                       f"length", e)
            W[e[0] - 1, e[1] - 1] = W[e[1] - 1, e[0] - 1] = float(e[2])
        return W, None, tuple((e[0] - 1, e[1] - 1) for e in edges)
    shape = r.string("shape", choices=SHAPES)
    side = r.number("side", 1.0, lo=0.0, lo_open=True, what="a positive number")
    if shape == "hexagon" and not r.has("robots") and n != 6:
        raise ScenarioError(f"{r.origin}: key '{r.key('shape')}': the hexagon needs 6 robots, "
                            f"got {n} (robots.count); name six with robots = [...]")
    members = r.raw("robots", list(range(1, n + 1)))
    if (not isinstance(members, list) or len(set(members)) != len(members)
            or any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= n
                   for i in members)):
        r.fail("robots", f"distinct robot numbers in 1..{n}", members)
    k = len(members)
    if shape == "hexagon":
        if k != 6:
            raise ScenarioError(f"{r.origin}: key '{r.key('robots')}': the hexagon needs 6 "
                                f"robots, got {k}")
        Wk, Pk = hexagon_weights(side), hexagon_positions(side)
    else:
        if k < 2:
            r.fail("robots", "at least 2 robots for a formation", members)
        if shape == "line":
            Pk = np.stack([side * (np.arange(k) - (k - 1) / 2), np.zeros(k)], -1)
        else:  # regular polygon of side `side`
            radius = side / (2 * np.sin(np.pi / k))
            ang = 2 * np.pi * np.arange(k) / k
            Pk = radius * np.stack([np.cos(ang), np.sin(ang)], -1)
        Wk = np.linalg.norm(Pk[:, None] - Pk[None], axis=-1)  # every pair: rigid
    idx = np.asarray(members) - 1
    W[np.ix_(idx, idx)] = Wk
    P = np.full((n, 2), np.nan)
    P[idx] = Pk
    if shape == "hexagon":
        outline = [(a, b) for a in range(6) for b in range(a + 1, 6) if Wk[a, b] > 0]
    else:
        outline = [(a, a + 1) for a in range(k - 1)] + ([(k - 1, 0)] if shape == "polygon"
                                                        else [])
    return W, P, tuple((int(idx[a]), int(idx[b])) for a, b in outline)


def _value_function(r: _Reader, base: Path | None):
    v = r.raw("value_function", "analytic")
    if not isinstance(v, str) or not v:
        r.fail("value_function", '"analytic", "learned" or a checkpoint path', v)
    if v in ("analytic", "learned"):
        return v
    p = Path(v).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    if not p.is_file():
        r.fail("value_function", '"analytic", "learned" or an existing checkpoint file', v)
    return p


def parse_scenario(data: dict, origin: str = "scenario", base: Path | None = None
                   ) -> ScenarioSpec:
    """Check a scenario given as the dict a TOML file parses to; see `load_scenario`."""
    top = _Reader(data, "", origin)
    name = top.string("name", "scenario")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", name):
        top.fail("name", "a file-name-safe name (letters, digits, '.', '_', '-'; it names "
                 "the output files)", name)
    description = top.string("description", "")
    seed = top.integer("seed", 0, lo=0, hi=2**63 - 1, what="an integer in [0, 2**63 - 1]")

    rb = _Reader(top.raw("robots"), "robots", origin)
    n = rb.integer("count", lo=1, hi=MAX_ROBOTS, what=f"an integer in [1, {MAX_ROBOTS}]")
    model = rb.string("model", "single-integrator", choices=ROBOT_MODELS)
    pos = rb.raw("positions")
    if isinstance(pos, dict):
        sub = _Reader(pos, "robots.positions", origin)
        box = _numeric_array(sub.raw("random"))
        if box is None or box.shape != (2, 2) or np.any(box[0] >= box[1]):
            sub.fail("random", "[[lo_x, lo_y], [hi_x, hi_y]] with lo < hi", sub.table["random"])
        sep = sub.number("min_separation", 0.0, lo=0.0, what="a non-negative number")
        sub.done({"random", "min_separation"})
        positions = PositionDraw(box[0], box[1], sep)
    else:
        positions = _numeric_array(pos)
        if positions is None or positions.shape != (n, 2):
            rb.fail("positions", f"{n} positions [[x, y], ...] (robots.count = {n}) or "
                    f"{{random = [[lo_x, lo_y], [hi_x, hi_y]]}}", pos)
    headings = rb.raw("headings", [0.0] * n)
    headings = _vector(rb, "headings", headings, n, f"{n} headings (rad)")
    speed = rb.number("speed_limit", 0.5, lo=1e-3, hi=1e3, what="a number in [1e-3, 1e3]")
    ell = rb.number("ell", 0.1, lo=0.0, lo_open=True, what="a positive number")
    omega = rb.number("omega_max", None, lo=0.0, lo_open=True, what="a positive number")
    rb.done({"count", "model", "positions", "headings", "speed_limit", "ell", "omega_max"})
    robots = RobotsSpec(n, model, positions, headings, speed, ell, omega)

    task_list = top.raw("tasks")
    if not isinstance(task_list, list) or not task_list:
        top.fail("tasks", "a non-empty array of tables ([[tasks]])", task_list)
    tasks, names = [], {}
    for k, table in enumerate(task_list):
        tr = _Reader(table, f"tasks[{k}]", origin)
        tname = tr.string("name")
        if not tname or tname in names:
            tr.fail("name", "a non-empty name used by no other task", tname)
        tr.where = f"tasks.{tname}"
        names[tname] = k
        ttype = tr.string("type", choices=TASK_TYPES)
        desc = tr.string("description", "")
        vf = _value_function(tr, base)
        if ttype == "formation":
            W, P, drawn = _formation_W(tr, n)
            tr.done({"name", "type", "description", "value_function", "shape", "side",
                     "robots", "edges"})
            tasks.append(TaskSpec(tname, ttype, desc, vf, W=W, shape=P, edges=drawn))
        else:
            j = tr.integer("robot", lo=1, hi=n, what=f"a robot number in 1..{n}")
            g = tr.raw("goal")
            goal = _random_box(tr, "goal", g, 2) if isinstance(g, dict) else \
                _vector(tr, "goal", g, 2, "[x, y] or {random = [[lo_x, lo_y], [hi_x, hi_y]]}")
            tr.done({"name", "type", "description", "value_function", "robot", "goal"})
            tasks.append(TaskSpec(tname, ttype, desc, vf, robot=j - 1, goal=goal))

    sched = top.raw("schedule")
    if not isinstance(sched, list) or not sched:
        top.fail("schedule", "a non-empty array of tables ([[schedule]])", sched)
    phases = []
    for k, table in enumerate(sched):
        pr = _Reader(table, f"schedule[{k}]", origin)
        t = pr.number("t", lo=0.0, what="a start time >= 0 (s)")
        if k == 0 and t != 0:
            pr.fail("t", "0 for the first stack", t)
        if phases and t <= phases[-1].t:
            pr.fail("t", f"a time after the previous stack's {phases[-1].t}", t)
        st = pr.raw("stack")
        phases.append(PhaseSpec(t, _stack(pr, st, names)))
        pr.done({"t", "stack"})

    cr = _Reader(top.raw("controller", {}), "controller", origin)
    kappa = _scalar_or_random(cr, "kappa", 10.0, 1e-2, 1e4, "values in [1e-2, 1e4]")
    l_ = _scalar_or_random(cr, "l", 1e-3, 1e-6, 0.5, "values in [1e-6, 0.5]")
    radius = cr.number("safety_radius", None, lo=0.0, lo_open=True, what="a positive number")
    gamma = cr.number("safety_gamma", 5.0, lo=0.0, lo_open=True, what="a positive number")
    qp_tol = cr.number("qp_tol", None, lo=1e-14, hi=0.1, what="a number in [1e-14, 0.1]")
    cr.done({"kappa", "l", "safety_radius", "safety_gamma", "qp_tol"})

    sr = _Reader(top.raw("simulation"), "simulation", origin)
    dt = sr.number("dt", 1e-3, lo=0.0, hi=0.1, lo_open=True, what="a step in (0, 0.1] s")
    horizon = sr.number("horizon", lo=0.0, lo_open=True, what="a positive duration (s)")
    every = sr.integer("record_every", 50, lo=1, what="an integer >= 1")
    dtype = sr.string("dtype", "float64", choices=DTYPES)
    sr.done({"dt", "horizon", "record_every", "dtype"})

    top.done({"name", "description", "seed", "robots", "tasks", "schedule", "controller",
              "simulation"})
    spec = ScenarioSpec(name, description, seed, robots, tuple(tasks), tuple(phases),
                        ControllerSpec(kappa, l_, radius, gamma, qp_tol),
                        SimulationSpec(dt, horizon, every, dtype), origin=origin)
    return check_spec(spec, origin)


def _stack(pr: _Reader, st, names: dict):
    if isinstance(st, dict):
        sub = _Reader(st, pr.key("stack"), pr.origin)
        pool = sub.raw("random")
        if (not isinstance(pool, list) or not pool or any(p not in names for p in pool)
                or len(set(pool)) != len(pool)):
            sub.fail("random", "distinct task names (" + ", ".join(names) + ")", pool)
        lv = sub.integer("min_levels", 2, lo=1, hi=len(pool),
                         what=f"an integer in [1, {len(pool)}]")
        sub.done({"random", "min_levels"})
        return StackDraw(tuple(names[p] for p in pool), lv)
    if not isinstance(st, list) or not st or not all(isinstance(lv, list) and lv for lv in st):
        pr.fail("stack", 'levels of task names, e.g. [["goal-1"], ["formation"]]', st)
    seen, levels = set(), []
    for lv in st:
        for nm in lv:
            if nm not in names:
                pr.fail("stack", "task names defined in [[tasks]] (" + ", ".join(names) + ")",
                        nm)
            if nm in seen:
                pr.fail("stack", "each task in at most one level", nm)
            seen.add(nm)
        levels.append(tuple(names[nm] for nm in lv))
    return tuple(levels)


def check_spec(spec: ScenarioSpec, origin: str = "scenario") -> ScenarioSpec:
    """Checks that need several keys together; returns `spec` or raises ScenarioError."""
    sim = spec.simulation
    if spec.schedule[-1].t >= sim.horizon:
        raise ScenarioError(f"{origin}: key 'schedule': the last stack starts at "
                            f"{spec.schedule[-1].t} s, not before simulation.horizon = "
                            f"{sim.horizon} s")
    for t in spec.phase_ends:
        if abs(round(t / sim.dt) * sim.dt - t) > 1e-9 * max(1.0, t):
            raise ScenarioError(f"{origin}: key 'simulation.dt': {sim.dt} must divide every "
                                f"switch time and the horizon {spec.phase_ends} s into whole "
                                f"numbers of steps")
    from prioqp_jax.limits import MAX_STEPS

    if sim.num_steps > MAX_STEPS:
        raise ScenarioError(f"{origin}: key 'simulation.dt': {sim.num_steps} steps; at most "
                            f"{MAX_STEPS} are supported")
    if sim.num_steps % sim.record_every:
        raise ScenarioError(f"{origin}: key 'simulation.record_every': "
                            f"{sim.record_every} must divide the {sim.num_steps} steps")
    c = spec.controller
    if c.safety_gamma * sim.dt > 1:
        raise ScenarioError(f"{origin}: key 'controller.safety_gamma': safety_gamma * dt "
                            f"must be at most 1, got {c.safety_gamma} * {sim.dt}")
    pos = spec.robots.positions
    if c.safety_radius is not None and spec.robots.count > 1:
        gap = pos.min_separation if isinstance(pos, PositionDraw) else float(min_pair_distance(pos))
        if c.safety_radius >= gap:
            what = ("robots.positions.min_separation" if isinstance(pos, PositionDraw)
                    else "the closest initial pair")
            raise ScenarioError(f"{origin}: key 'controller.safety_radius': "
                                f"{c.safety_radius} must be below {what} ({gap:.4g})")
    used = set()
    for p in spec.schedule:
        used |= set(p.stack.tasks) if isinstance(p.stack, StackDraw) else \
            {i for lv in p.stack for i in lv}
    idle = [spec.tasks[i].name for i in range(len(spec.tasks)) if i not in used]
    if idle:
        raise ScenarioError(f"{origin}: key 'schedule': task '{idle[0]}' is in no stack")
    return spec


def load_scenario(path) -> ScenarioSpec:
    """Read and check a scenario file.

    Raises:
        ScenarioError: the file is missing, is not TOML, or a key is unknown, of the wrong
            type or out of range (one line naming the key and what was expected).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read the scenario file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text (TOML) file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML ({e})") from None
    return parse_scenario(data, origin=str(path), base=path.parent)
