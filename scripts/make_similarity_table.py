"""Make viscoimpact_jax/_method/similarity_table.py: the normal similarity solution of Eq. (25) as
Chebyshev series.

In Hertz units (X = x / x_h, T = t V0x / x_h) Eq. (25) reads (4/5) X'' + beta X' X^(1/2) + X^(3/2) =
0, X(0) = 0, X'(0) = 1, with beta = 3 tan_E V0x / (omega_x x_h) a function of tan_E alone
(docs/model.md, "Similarity"). This script integrates it in the Sundman time theta (dT = 2 X^(1/2)
dtheta) with scipy DOP853 at rtol 1e-13 on Chebyshev nodes and fits:

- the overlap end (X returns to 0), in the variable beta: restitution, T_end, T_1, X_m, theta_end;
- the force end (beta X' + X = 0, Eq. 24), in the variable u = (beta / beta_max)^(1/2), as
  differences from the overlap end divided by u^2 (theta_end: divided by u), so that values and
  derivatives stay finite at beta = 0, where both ends coincide.

It also writes viscoimpact_jax/_method/dopri8.py, the Dormand-Prince 8 tableau of diffrax.Dopri8
that Similarity steps Eq. (53) with, as plain floats: importing diffrax (and equinox) cost 0.5 s of
every process's start, and Similarity needs nothing else of it.

Run: python scripts/make_similarity_table.py [--check | --tableau]. --check compares the shipped
table with a fresh integration at random points and exits 1 if any relative error exceeds 1e-11;
--tableau writes the tableau only.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np
from numpy.polynomial import chebyshev as C
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

N_COEF = 32
RTOL = 1e-13
OUT = os.path.join(
    os.path.dirname(__file__), "..", "viscoimpact_jax", "_method", "similarity_table.py"
)
OUT_TABLEAU = os.path.join(
    os.path.dirname(__file__), "..", "viscoimpact_jax", "_method", "dopri8.py"
)
OVERLAP = ("restitution", "T_end", "T_1", "X_m", "theta_end")
FORCE = ("restitution", "T_end", "theta_end")


def beta_of_tan_E(tan_E):
    """beta = 3 tan_E k_x^(-1/10) / c_x, with k_x of Eq. (39) and c_x = omega_x / omega_0x of Eq.
    (78)."""
    k_x = (math.pi - 3 * tan_E) / (math.pi + 3 * tan_E)
    c_x = math.sqrt(0.5 * (1 + math.sqrt(max((1 - 3 * tan_E) * (1 + 3 * tan_E), 0.0))))
    return 3 * tan_E * k_x**-0.1 / c_x


BETA_MAX = beta_of_tan_E(1.0 / 3.0)


def _rhs(theta, z, beta):
    S, Xd, T = z
    return [Xd, -2.5 * S * S * (beta * Xd + S * S), 2 * S]


def solve(beta):
    """Both contact ends of the scaled Eq. (25): dict of floats."""
    past_end = lambda t, z, b: z[0] + 0.25  # noqa: E731 (S = -1/4: well past the overlap end S = 0)
    past_end.terminal = True
    sol = solve_ivp(
        _rhs,
        (0.0, 20.0),
        [0.0, 1.0, 0.0],
        args=(beta,),
        method="DOP853",
        rtol=RTOL,
        atol=1e-16,
        dense_output=True,
        events=past_end,
    )
    z, stop = sol.sol, sol.t[-1]
    root = lambda f, a, b: brentq(f, a, b, xtol=1e-16, rtol=1e-15)  # noqa: E731
    th1 = root(lambda t: z(t)[1], 1e-3, stop)
    th_o = root(lambda t: z(t)[0], th1, stop)
    g = lambda t: beta * z(t)[1] + z(t)[0] ** 2  # noqa: E731 (beta X' + X = 0, Eq. 24)
    th_f = th_o if beta == 0 else root(g, th1, th_o)
    z1, zo, zf = z(th1), z(th_o), z(th_f)
    return {
        "overlap": {
            "restitution": -zo[1],
            "T_end": zo[2],
            "T_1": z1[2],
            "X_m": z1[0] ** 2,
            "theta_end": th_o,
        },
        "force": {"restitution": -zf[1], "T_end": zf[2], "theta_end": th_f},
    }


def force_difference(name, force, overlap, u):
    """The tabulated form of a force-end value: (F_force - F_overlap) / u^2 (theta_end: / u)."""
    return (force - overlap) / (u if name == "theta_end" else u * u)


def fit_tables():
    x = np.cos(np.pi * (np.arange(N_COEF) + 0.5) / N_COEF)  # Chebyshev nodes in (-1, 1)
    beta_o = (x + 1) / 2 * BETA_MAX
    u = (x + 1) / 2
    rows_o = [solve(b)["overlap"] for b in beta_o]
    rows_f = [solve(BETA_MAX * v * v) for v in u]
    tables = {"overlap": {k: C.chebfit(x, [r[k] for r in rows_o], N_COEF - 1) for k in OVERLAP}}
    tables["force"] = {
        k: C.chebfit(
            x,
            [force_difference(k, r["force"][k], r["overlap"][k], v) for r, v in zip(rows_f, u)],
            N_COEF - 1,
        )
        for k in FORCE
    }
    return tables


def evaluate(tables, beta):
    """The tables at beta, in plain numpy (the check's independent evaluation)."""
    xo = 2 * beta / BETA_MAX - 1
    u = math.sqrt(beta / BETA_MAX)
    over = {k: C.chebval(xo, c) for k, c in tables["overlap"].items()}
    force = {
        k: over[k] + (u if k == "theta_end" else u * u) * C.chebval(2 * u - 1, c)
        for k, c in tables["force"].items()
    }
    return {"overlap": over, "force": force}


def truncate(c, scale, tol=1e-13):
    """Drop the trailing coefficients below tol * scale (each costs one multiply-add per impact)."""
    keep = np.nonzero(np.abs(c) > tol * scale)[0]
    return c[: int(keep[-1]) + 1 if keep.size else 1]


def write(tables):
    lines = [
        '"""Generated by scripts/make_similarity_table.py: do not edit. Chebyshev coefficients of '
        "the normal",
        "similarity solution of Eq. (25) (see viscoimpact_jax._method.similarity and "
        'docs/model.md, "Similarity")."""',
        "",
        f"BETA_MAX = {BETA_MAX!r}",
        "",
    ]
    for end, tab in tables.items():
        lines.append(f"{end.upper()} = {{")
        for k, c in tab.items():
            c = truncate(c, abs(tables["overlap"][k][0]))
            lines.append(f"    {k!r}: (")
            lines += [f"        {float(v)!r}," for v in c]
            lines.append("    ),")
        lines.append("}")
        lines.append("")
    with open(OUT, "w") as fh:
        fh.write("\n".join(lines))


def write_tableau():
    import diffrax

    t = diffrax.Dopri8.tableau
    rows = {
        "A_LOWER": [[float(a) for a in row] for row in t.a_lower],
        "B_SOL": [float(b) for b in t.b_sol],
        "B_ERROR": [float(b) for b in t.b_error],
        "C": [float(c) for c in t.c],
    }
    lines = [
        '"""Generated by scripts/make_similarity_table.py: do not edit. The Dormand-Prince 8(7) '
        "tableau of",
        f"diffrax.Dopri8 (diffrax {diffrax.__version__}), as floats (see the script's "
        'docstring)."""',
        "",
    ]
    for name, v in rows.items():
        lines.append(f"{name} = {_as_tuple(v)}")
    with open(OUT_TABLEAU, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def _as_tuple(v):
    if isinstance(v, list) and v and isinstance(v[0], list):
        return "(\n" + "".join(f"    {_as_tuple(r)},\n" for r in v) + ")"
    return "(" + ", ".join(repr(x) for x in v) + ("," if len(v) == 1 else "") + ")"


def check():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from viscoimpact_jax._method import similarity_table as t

    tables = {
        "overlap": {k: np.asarray(v) for k, v in t.OVERLAP.items()},
        "force": {k: np.asarray(v) for k, v in t.FORCE.items()},
    }
    rng = np.random.default_rng(1)
    worst = 0.0
    for beta in np.concatenate([rng.uniform(0, BETA_MAX, 40), [0.0, 1e-10, 1e-6, BETA_MAX]]):
        ref, got = solve(beta), evaluate(tables, beta)
        for end in ref:
            for k, v in ref[end].items():
                worst = max(worst, abs(got[end][k] / v - 1))
    print(f"worst relative error of the shipped table against a fresh integration: {worst:.2e}")
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--tableau", action="store_true")
    args = ap.parse_args(argv)
    if args.check:
        sys.exit(0 if check() < 1e-11 else 1)
    write_tableau()
    print(f"wrote {os.path.normpath(OUT_TABLEAU)}")
    if not args.tableau:
        write(fit_tables())
        print(f"wrote {os.path.normpath(OUT)}")


if __name__ == "__main__":
    main()
