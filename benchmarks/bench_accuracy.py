"""The speed/accuracy trade: closed form and numerical integration against a scipy DOP853 reference.

Run: python benchmarks/bench_accuracy.py [--n 10000] [--n-ref 300] [--n-loop 100] [--plot
docs/closed_form_error.png]

Grid (random, seeded): tan_E in [0, 0.33), tan_G in [0, 0.99), |v| from 0.01 to 30 m/s, incidence
5-85 degrees from the surface, E' from 1 MPa to 200 GPa (log-uniform), G' = E'/(2(1+nu)), nu in
[0.2, 0.5], k_p in [1, 1.6], steel spheres of radius 1-30 mm, spin in [-50, 50] rad/s. Scenes
outside the validity domain (x_m >= 1.4 R for soft, fast impacts) are flagged by the library and
counted, not scored.

Columns: microseconds per impact (jit+vmap over --n impacts, run time, best of 3), compile time, and
the maximum relative error over --n-ref scenes of restitution and contact_time, and of
v_tangential_exit relative to the incoming speed |v| (v_tangential_exit passes through 0, so its own
size is no scale). The reference is scipy solve_ivp(DOP853, rtol 1e-12) of the same Eqs. (25), (53)
(benchmarks/scipy_model.py). The baseline a user would write, a scipy per-impact loop (RK45 and
DOP853 at rtol 1e-6), is timed in the same run on --n-loop impacts.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import scipy_model  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402

OUTPUTS = ("restitution", "contact_time", "v_tangential_exit")
FIELDS = (
    "E_storage",
    "E_loss",
    "G_storage",
    "G_loss",
    "k_p",
    "k_h",
    "radius",
    "mass",
    "v_normal",
    "v_tangential",
    "spin",
)


def grid(n, seed=0):
    """The benchmark grid as a dict of float64 arrays (one entry per impact)."""
    rng = np.random.default_rng(seed)
    E1 = 10 ** rng.uniform(6, math.log10(2e11), n)
    G1 = E1 / (2 * (1 + rng.uniform(0.2, 0.5, n)))
    tan_E, tan_G = rng.uniform(0, 0.33, n), rng.uniform(0, 0.99, n)
    speed = 10 ** rng.uniform(-2, math.log10(30), n)
    ang = np.deg2rad(rng.uniform(5, 85, n))
    R = 10 ** rng.uniform(-3, math.log10(0.03), n)
    return dict(
        E_storage=E1,
        E_loss=tan_E * E1,
        G_storage=G1,
        G_loss=tan_G * G1,
        k_p=rng.uniform(1, 1.6, n),
        k_h=np.ones(n),
        radius=R,
        mass=4 / 3 * np.pi * R**3 * 7800,
        v_normal=speed * np.sin(ang),
        v_tangential=speed * np.cos(ang),
        spin=rng.uniform(-50, 50, n),
    )


def split(p, dtype=np.float64):
    arr = {k: jnp.asarray(v, dtype=dtype) for k, v in p.items()}
    return (vi.Material(*(arr[k] for k in FIELDS[:6])), vi.Scene(*(arr[k] for k in FIELDS[6:])))


def make(method):
    def f(p):
        r = vi.simulate(*split(p, p["E_storage"].dtype), method=method, throw=False)
        return {k: getattr(r, k) for k in OUTPUTS + ("omega_x", "omega_s", "valid")}

    return jax.jit(f)


def timed(fn, p, repeat=3):
    t0 = time.perf_counter()
    compiled = fn.lower(p).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(p))
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(p))
        best = min(best, time.perf_counter() - t0)
    return out, compile_s, best


def errors(out, ref, p, idx):
    """Max relative errors over the reference scenes that both the method and the reference
    handle."""
    ok = np.asarray(out["valid"])[idx] & ref["ok"]
    speed = np.hypot(p["v_normal"][idx], p["v_tangential"][idx])
    e = {}
    for k in OUTPUTS:
        mine = np.asarray(out[k], dtype=np.float64)[idx]
        scale = speed if k == "v_tangential_exit" else np.abs(ref[k])
        e[k] = float(np.max(np.abs(mine - ref[k])[ok] / scale[ok]))
    return e, int(ok.sum())


def reference(p, idx, omega_x, omega_s, **kw):
    ref = {k: np.full(idx.size, np.nan) for k in OUTPUTS}
    ref["ok"] = np.zeros(idx.size, bool)
    for j, i in enumerate(idx):
        mat, sc = split({k: v[i] for k, v in p.items()})
        try:
            r = scipy_model.integrate(mat, sc, omega_x[i], omega_s[i], **kw)
        except RuntimeError:
            continue
        for k in OUTPUTS:
            ref[k][j] = r[k]
        ref["ok"][j] = True
    return ref


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n", type=int, default=10_000, help="impacts per timed batch")
    ap.add_argument(
        "--n-ref", type=int, default=300, help="scenes scored against the scipy reference"
    )
    ap.add_argument("--n-loop", type=int, default=100, help="impacts in the timed scipy loop")
    ap.add_argument("--plot", default=None, help="write the closed-form error figure here (png)")
    ap.add_argument(
        "--n-grad", type=int, default=1000, help="scenes in the gradient finiteness check"
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, {os.cpu_count()} CPU cores; "
        f"batch {args.n:,} impacts, {args.n_ref} reference scenes, scipy loop over {args.n_loop}\n"
    )
    p = grid(args.n, args.seed)
    idx = np.arange(min(args.n_ref, args.n))
    cf64 = make(vi.ClosedForm())(p)
    omega_x, omega_s = np.asarray(cf64["omega_x"]), np.asarray(cf64["omega_s"])
    t0 = time.perf_counter()
    ref = reference(p, idx, omega_x, omega_s)
    ref_s = time.perf_counter() - t0
    n_valid = int(np.asarray(cf64["valid"]).sum())
    print(
        f"valid scenes in the batch: {n_valid:,} of {args.n:,} (the rest: outside the validity "
        "domain, flagged)"
    )
    print(f"reference: scipy DOP853 rtol 1e-12, {int(ref['ok'].sum())} scenes in {ref_s:.1f} s\n")

    rows = []
    variants = [
        ("closed form", vi.ClosedForm(), np.float64),
        ("closed form", vi.ClosedForm(), np.float32),
    ]
    for rtol in (1e-3, 1e-6, 1e-9):
        variants.append(
            (f"numerical rtol {rtol:g}", vi.Numerical(rtol=rtol, atol=rtol * 1e-3), np.float64)
        )
    variants.append(("numerical rtol 0.001", vi.Numerical(rtol=1e-3, atol=1e-6), np.float32))
    variants.append(("numerical rtol 1e-06", vi.Numerical(rtol=1e-6, atol=1e-9), np.float32))
    for label, method, dtype in variants:
        pd = {k: jnp.asarray(v, dtype=dtype) for k, v in p.items()}
        out, compile_s, run_s = timed(make(method), pd)
        e, n_scored = errors(out, ref, p, idx)
        nonfinite = int(sum(np.sum(~np.isfinite(np.asarray(out[k]))) for k in OUTPUTS))
        rows.append(
            (label, np.dtype(dtype).name, 1e6 * run_s / args.n, compile_s, e, n_scored, nonfinite)
        )

    loops = []
    for meth in ("RK45", "DOP853"):
        t0 = time.perf_counter()
        lref = reference(
            p,
            idx[: args.n_loop] if args.n_loop <= idx.size else np.arange(args.n_loop),
            omega_x,
            omega_s,
            method=meth,
            rtol=1e-6,
            atol_rel=1e-9,
        )
        us = 1e6 * (time.perf_counter() - t0) / args.n_loop
        e, n_scored = errors(
            {k: np.pad(lref[k], (0, args.n - lref[k].size)) for k in OUTPUTS}
            | {"valid": np.pad(lref["ok"], (0, args.n - lref["ok"].size))},
            {k: v[: lref["ok"].size] for k, v in ref.items()},
            p,
            idx[: lref["ok"].size],
        )
        loops.append((f"scipy {meth} loop, rtol 1e-6", us, e, n_scored))

    print(
        "| method | dtype | us / impact | compile [s] | max rel err restitution | contact_time | "
        "v_tangential_exit (/ |v|) | scored | non-finite |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for label, d, us, c, e, n_s, nf in rows:
        print(
            f"| {label} | {d} | {us:.2f} | {c:.2f} | {e['restitution']:.2e} | "
            f"{e['contact_time']:.2e} | "
            f"{e['v_tangential_exit']:.2e} | {n_s} | {nf} |"
        )
    for label, us, e, n_s in loops:
        print(
            f"| {label} | float64 | {us:.1f} | - | {e['restitution']:.2e} | "
            f"{e['contact_time']:.2e} | "
            f"{e['v_tangential_exit']:.2e} | {n_s} | 0 |"
        )
    num6 = next(r for r in rows if r[0] == "numerical rtol 1e-06" and r[1] == "float64")
    for label, us, *_ in loops:
        print(
            f"\nnumerical rtol 1e-6 (float64) is {us / num6[2]:.0f}x faster per impact than the "
            f"{label}"
        )
    worst6 = max(num6[4].values())
    print(f"numerical rtol 1e-6 (float64): worst error {worst6:.2e} (target <= 1e-5)")

    gradient_check(p, args.n_grad)
    if args.plot:
        plot(p, cf64, ref, idx, args.plot)


def gradient_check(p, n):
    """Non-finite entries of jacfwd (all 11 fields) over the first n grid scenes, per method and
    dtype."""
    print(
        f"\ngradients: jax.jacfwd of {', '.join(OUTPUTS)} w.r.t. all 11 Material/Scene fields, {n} "
        "grid scenes"
    )
    print("| method | dtype | non-finite values | non-finite gradient entries | valid scenes |")
    print("|---|---|---|---|---|")
    for label, method in (
        ("closed form", vi.ClosedForm()),
        ("numerical rtol 1e-6", vi.Numerical()),
    ):
        for dtype in (np.float64, np.float32):

            def f(x):
                mat = vi.Material(*x[:6])
                sc = vi.Scene(*x[6:])
                r = vi.simulate(mat, sc, method=method, throw=False)
                return jnp.stack([getattr(r, k) for k in OUTPUTS]), r.valid

            X = jnp.asarray(np.stack([p[k][:n] for k in FIELDS], axis=1), dtype=dtype)
            (vals, valid), J = jax.jit(
                jax.vmap(lambda x: (f(x), jax.jacfwd(lambda y: f(y)[0])(x)))
            )(X)
            print(
                f"| {label} | {np.dtype(dtype).name} | "
                f"{int(np.sum(~np.isfinite(np.asarray(vals))))} | "
                f"{int(np.sum(~np.isfinite(np.asarray(J))))} | {int(np.sum(np.asarray(valid)))} of "
                f"{n} |"
            )


def plot(p, cf64, ref, idx, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viscoimpact_jax._io import atomic_savefig

    ok = np.asarray(cf64["valid"])[idx] & ref["ok"]
    tan_E = (p["E_loss"] / p["E_storage"])[idx][ok]
    speed = np.hypot(p["v_normal"], p["v_tangential"])[idx][ok]
    err = np.abs(np.asarray(cf64["restitution"])[idx][ok] / ref["restitution"][ok] - 1)
    errt = np.abs(np.asarray(cf64["contact_time"])[idx][ok] / ref["contact_time"][ok] - 1)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, e, name in ((axes[0], err, "restitution"), (axes[1], errt, "contact_time")):
        sc = ax.scatter(tan_E, np.maximum(e, 1e-16), c=np.log10(speed), s=12, cmap="viridis")
        ax.set_yscale("log")
        ax.set_xlabel("tan_E = E''/E'")
        ax.set_ylabel(f"closed-form relative error of {name}")
        ax.grid(alpha=0.3)
    fig.colorbar(sc, ax=axes, label="log10 |v| [m/s]")
    fig.suptitle(
        "Closed form (docs/model.md C: equal-work constants) against scipy DOP853 of Eqs. (25), "
        "(53)"
    )
    atomic_savefig(fig, path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
