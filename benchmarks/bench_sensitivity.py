"""Sensitivity throughput: forward-mode Jacobians (all 11 fields) against forward runs and against
central finite differences with the numpy model, in the same run.

Run: python benchmarks/bench_sensitivity.py [--n 100000] [--n-numerical 1000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import numpy_model  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402
from viscoimpact_jax._sensitivity import _values_and_jacobian

KEYS = ("E1", "E2", "G1", "G2", "k_p", "k_h", "R", "m", "V", "vt", "w")
OUTPUTS = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def best(fn, repeat=3):
    out, t = None, np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return out, t


def numpy_fd(inp, rel=1e-6):
    """Central-difference Jacobian (n, 4, 11) of the numpy closed form: 22 vectorized
    evaluations."""
    n = inp["E1"].size
    J = np.empty((n, 4, len(KEYS)))
    for j, k in enumerate(KEYS):
        h = rel * np.where(inp[k] != 0, np.abs(inp[k]), 1.0)
        plus, minus = dict(inp), dict(inp)
        plus[k], minus[k] = inp[k] + h, inp[k] - h
        fp = np.stack(numpy_model.closed_form(*(plus[q] for q in KEYS)), axis=1)
        fm = np.stack(numpy_model.closed_form(*(minus[q] for q in KEYS)), axis=1)
        J[:, :, j] = (fp - fm) / (2 * h[:, None])
    return J


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--n-numerical", type=int, default=1000)
    args = ap.parse_args(argv)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {os.cpu_count()} CPU cores\n")
    rows = []
    for label, method, n in (
        ("closed form", vi.ClosedForm(), args.n),
        ("numerical rtol 1e-6", vi.Numerical(), args.n_numerical),
    ):
        inp = numpy_model.random_inputs(n, seed=1)
        X = jnp.asarray(np.stack([inp[k] for k in KEYS], axis=1))
        kw = dict(outputs=OUTPUTS, method=method, tangential=True)
        t0 = time.perf_counter()
        jac = _values_and_jacobian.lower(X, **kw).compile()
        c_jac = time.perf_counter() - t0
        (y, J, valid, _), t_jac = best(lambda: jax.block_until_ready(jac(X)))

        def fwd_fn(x):
            r = method.simulate(vi.Material(*x[:, :6].T), vi.Scene(*x[:, 6:].T), True)
            return jnp.stack([getattr(r, o) for o in OUTPUTS], axis=1)

        t0 = time.perf_counter()
        fwd = jax.jit(fwd_fn).lower(X).compile()
        c_fwd = time.perf_counter() - t0
        _, t_fwd = best(lambda: jax.block_until_ready(fwd(X)))
        rows.append((label, "jax jacfwd, 11 directions", n, c_jac, t_jac))
        rows.append((label, "jax forward run (values only)", n, c_fwd, t_fwd))
        if isinstance(method, vi.ClosedForm):
            J_fd, t_fd = best(lambda: numpy_fd(inp))
            rows.append((label, "numpy central FD (22 evaluations)", n, float("nan"), t_fd))
            ok = np.asarray(valid)
            scale = (
                np.abs(np.asarray(y))[:, :, None]
                / np.where(np.asarray(X) != 0, np.abs(np.asarray(X)), 1.0)[:, None, :]
            )
            el_ad, el_fd = np.asarray(J) / scale, J_fd / scale
            diff = np.nanmax(np.abs(el_ad - el_fd)[ok])
    print("| method | what | scenes | compile [s] | run [s] | scenes / s |")
    print("|---|---|---|---|---|---|")
    for label, what, n, c, t in rows:
        cs = "-" if np.isnan(c) else f"{c:.2f}"
        print(f"| {label} | {what} | {n:,} | {cs} | {t:.4f} | {n / t:.3e} |")
    by = {(a, b): t / n for a, b, n, _, t in rows}
    cf_j, cf_f = (
        by[("closed form", "jax jacfwd, 11 directions")],
        by[("closed form", "jax forward run (values only)")],
    )
    fd = by[("closed form", "numpy central FD (22 evaluations)")]
    print(
        f"\nclosed form: a full 4 x 11 Jacobian costs {cf_j / cf_f:.1f} forward runs; "
        f"jax jacfwd is {fd / cf_j:.1f}x faster than numpy central differences"
    )
    print(
        f"closed form: max |elasticity(AD) - elasticity(numpy FD, step 1e-6)| = {diff:.2e} (FD "
        "truncation/rounding)"
    )
    nm_j, nm_f = (
        by[("numerical rtol 1e-6", "jax jacfwd, 11 directions")],
        by[("numerical rtol 1e-6", "jax forward run (values only)")],
    )
    print(
        f"numerical: a full Jacobian costs {nm_j / nm_f:.1f} forward runs ({1e6 * nm_j:.1f} us per "
        "scene)"
    )


if __name__ == "__main__":
    main()
