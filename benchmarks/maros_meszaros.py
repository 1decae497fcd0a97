"""The Maros-Meszaros convex QP test set (the small dense problems): status, objective and
time per problem, against the published optimal objectives.

    python benchmarks/maros_meszaros.py --data ../shared/testdata/maros_meszaros [--out DIR]

The data folder holds ``NAME.npz`` (dense ``P, q, r, G, h, A, b``; ``G[m_gen_ineq:]`` are
variable bounds written as rows) and ``optcosts.json``; nothing of it is copied into the
project. Without the folder the script says so and exits 0. Each problem is solved once in
float64 by ``solve_qp`` with its variable bounds passed as ``lb, ub`` (a dense Hessian turns
them back into rows internally) and default settings.

A problem counts as *solved* when the status is ``SOLVED`` and the objective is within
``1e-6`` of the published one, relative to ``max(1, |f*|)`` (the published values have 8
significant digits). A *wrong SOLVED* is a ``SOLVED`` whose objective is further off, or
whose point violates a row or bound by more than ``1e-6`` relative to the row's scale; there
must be none. Writes ``OUT/maros_meszaros.json`` and ``OUT/maros_meszaros.md`` (the table
in the README's solver section).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script may; the library never does

import numpy as np  # noqa: E402

from prioqp_jax import QPStatus, solve_qp  # noqa: E402

OBJECTIVE_TOL = 1e-6


def load(path: Path) -> dict:
    """One problem as ``solve_qp`` arguments plus ``r`` and ``name``."""
    d = np.load(path)
    P, q, G, h, A, b = (np.asarray(d[k], np.float64) for k in ("P", "q", "G", "h", "A", "b"))
    n = q.shape[0]
    mg = int(d["m_gen_ineq"])
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    for row, val in zip(G[mg:], h[mg:], strict=True):  # bound rows: +-e_j' z <= val
        j = int(np.flatnonzero(row)[0])
        if row[j] > 0:
            ub[j] = min(ub[j], val / row[j])
        else:
            lb[j] = max(lb[j], val / row[j])
    return dict(name=path.stem, P=P, q=q, r=float(d["r"]), G=G[:mg], h=h[:mg], A=A, b=b,
                lb=lb, ub=ub)


def violation(pb: dict, z) -> float:
    """The largest row or bound violation relative to ``max(|rhs|, |row|_inf |z|_inf)``."""
    z = np.asarray(z, np.float64)
    zi = max(np.abs(z).max(initial=0.0), 1e-300)
    worst = 0.0
    for M, rhs, eq in ((pb["G"], pb["h"], False), (pb["A"], pb["b"], True)):
        if M.shape[0]:
            r = M @ z - rhs
            r = np.abs(r) if eq else np.maximum(r, 0.0)
            worst = max(worst, float(np.max(r / np.maximum(np.abs(rhs),
                                                           np.abs(M).max(axis=1) * zi))))
    for bound, sign in ((pb["ub"], 1.0), (pb["lb"], -1.0)):
        fin = np.isfinite(bound)
        if fin.any():
            r = np.maximum(sign * (z[fin] - bound[fin]), 0.0)
            worst = max(worst, float(np.max(r / np.maximum(np.abs(bound[fin]), zi))))
    return worst


def solve(pb: dict) -> dict:
    """Solve one problem (compile and solve timed apart) and grade it."""
    kw = dict(lb=pb["lb"], ub=pb["ub"])
    if pb["A"].shape[0]:
        kw.update(A=pb["A"], b=pb["b"])
    G, h = (pb["G"], pb["h"]) if pb["G"].shape[0] else (None, None)
    out = {"name": pb["name"], "n": int(pb["q"].shape[0]), "m": int(pb["G"].shape[0]),
           "p": int(pb["A"].shape[0]), "bounds": int(np.isfinite(pb["lb"]).sum()
                                                     + np.isfinite(pb["ub"]).sum()),
           "psd_singular": bool(np.linalg.eigvalsh(pb["P"])[0] <= 1e-12 * max(
               1.0, np.abs(pb["P"]).max()))}
    try:
        fn = jax.jit(lambda P, q, G, h, kw: solve_qp(P, q, G, h, **kw))
        t0 = time.perf_counter()
        compiled = fn.lower(pb["P"], pb["q"], G, h, kw).compile()
        out["compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(pb["P"], pb["q"], G, h, kw))
        out["solve_s"] = time.perf_counter() - t0
    except ValueError as e:  # refused before solving (e.g. an indefinite P)
        out.update(status="refused", reason=str(e), solved=False, wrong=False)
        return out
    z = np.asarray(sol.z)
    f = float(0.5 * z @ pb["P"] @ z + pb["q"] @ z + pb["r"])
    status = QPStatus(int(sol.status)).name
    out.update(status=status, iterations=int(sol.iterations),
               kkt_residual=float(sol.kkt_residual), objective=f,
               violation=violation(pb, z))
    return out


def grade(row: dict, optcost: float | None) -> dict:
    """Add the objective error and the verdicts ``solved`` / ``wrong``."""
    if row.get("status") == "refused":
        return row
    row["optimal_objective"] = optcost
    err = None if optcost is None else abs(row["objective"] - optcost) / max(1.0, abs(optcost))
    row["objective_error"] = err
    is_solved = row["status"] == "SOLVED"
    good = err is not None and err <= OBJECTIVE_TOL and row["violation"] <= OBJECTIVE_TOL
    row["solved"] = bool(is_solved and good)
    row["wrong"] = bool(is_solved and not good)
    return row


def markdown(rows: list[dict], info: dict) -> str:
    n_ok = sum(r["solved"] for r in rows)
    n_wrong = sum(r["wrong"] for r in rows)
    lines = [
        f"Maros-Meszaros, {len(rows)} dense problems (n <= 300, <= 1,000 rows): **{n_ok} "
        f"solved** (SOLVED, objective within {OBJECTIVE_TOL:g} of the published one relative "
        f"to max(1, |f*|), rows and bounds within {OBJECTIVE_TOL:g}), **{n_wrong} wrong "
        f"SOLVED**. `python benchmarks/maros_meszaros.py --data DIR`, {info['date']}, "
        f"{info['cpus']} CPU cores ({info['machine']}), jax {info['jax']}, float64.",
        "",
        "| problem | n | rows | eq | bounds | P singular | status | objective error | "
        "kkt_residual | iterations | solve s |",
        "|---|---:|---:|---:|---:|:---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r.get("status") == "refused":
            lines.append(f"| {r['name']} | {r['n']} | {r['m']} | {r['p']} | {r['bounds']} | "
                         f"{'yes' if r['psd_singular'] else ''} | refused: "
                         f"{r['reason'].split(':')[0]} | | | | |")
            continue
        err = "" if r["objective_error"] is None else f"{r['objective_error']:.1e}"
        lines.append(
            f"| {r['name']} | {r['n']} | {r['m']} | {r['p']} | {r['bounds']} | "
            f"{'yes' if r['psd_singular'] else ''} | {r['status']} | {err} | "
            f"{r['kkt_residual']:.1e} | {r['iterations']} | {r['solve_s']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/testdata/maros_meszaros",
                    help="folder with NAME.npz and optcosts.json")
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--names", default=None, help="comma list of problems (default: all)")
    args = ap.parse_args(argv)
    data = Path(args.data)
    files = sorted(data.glob("*.npz")) if data.is_dir() else []
    if not files:
        print(f"maros_meszaros: no problems at {data} (the data are not part of the project); "
              "nothing to do")
        return 0
    if args.names:
        want = set(args.names.split(","))
        files = [f for f in files if f.stem in want]
    optcosts = json.loads((data / "optcosts.json").read_text())
    info = {"date": datetime.date.today().isoformat(), "machine": platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "data": str(data)}
    rows = []
    for f in files:
        row = grade(solve(load(f)), optcosts.get(f.stem))
        rows.append(row)
        print(f"{row['name']:10s} {row.get('status', ''):18s} "
              f"err {row.get('objective_error') or 0:.1e} solve {row.get('solve_s', 0):.2f} s",
              flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"info": info, "problems": rows, "solved": sum(r["solved"] for r in rows),
               "wrong_solved": sum(r["wrong"] for r in rows), "total": len(rows),
               "objective_tol": OBJECTIVE_TOL}
    (out / "maros_meszaros.json").write_text(json.dumps(summary, indent=1))
    (out / "maros_meszaros.md").write_text(markdown(rows, info))
    print(f"solved {summary['solved']} / {len(rows)}, wrong SOLVED {summary['wrong_solved']}; "
          f"wrote {out / 'maros_meszaros.json'}, {out / 'maros_meszaros.md'}")
    return 1 if summary["wrong_solved"] else 0


if __name__ == "__main__":
    sys.exit(main())
