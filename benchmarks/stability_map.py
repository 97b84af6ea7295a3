"""Where float32 loses accuracy against float64: values and gradients, both methods, two planes.

Run: python benchmarks/stability_map.py [--n 24] [--plot docs/stability_map.png]   (about a minute)

Planes (other inputs fixed, 45 degree incidence at |v| = 1 m/s unless varied, steel sphere, k_p =
sqrt(2), nu = 0.5, tan_G = 0.2, spin 0):
  (tan_E, v_normal): tan_E in [0, 0.333], |v| from 1e-4 to 100 m/s, E' = 1 GPa, R = 1 cm. (E', R):
  E' from 1e5 to 1e12 Pa, R from 1e-5 to 1 m, tan_E = 0.2.
Per cell: the relative error of float32 against float64 of restitution, contact_time,
v_tangential_exit (relative to |v|) and spin_exit (relative to |v|/R), and the error of the gradient
as the largest absolute error of the elasticities d ln out / d ln p over the 11 Material and Scene
fields (elasticities are O(1), so this reads as a relative error). Cells outside the validity domain
(x_m >= 1.4 R) are masked.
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

import viscoimpact_jax as vi  # noqa: E402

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
OUTPUTS = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def plane_tanE_v(n):
    tan_E = np.linspace(0.0, 0.333, n)
    speed = np.logspace(-4, 2, n)
    T, S = np.meshgrid(tan_E, speed, indexing="ij")
    return T, S, _rows(E1=1e9, tan_E=T, R=0.01, speed=S), ("tan_E", tan_E), ("|v| [m/s]", speed)


def plane_E_R(n):
    E1 = np.logspace(5, 12, n)
    R = np.logspace(-5, 0, n)
    A, B = np.meshgrid(E1, R, indexing="ij")
    return A, B, _rows(E1=A, tan_E=0.2, R=B, speed=1.0), ("E' [Pa]", E1), ("R [m]", R)


def _rows(E1, tan_E, R, speed):
    E1, tan_E, R, speed = np.broadcast_arrays(
        np.asarray(E1, float),
        np.asarray(tan_E, float),
        np.asarray(R, float),
        np.asarray(speed, float),
    )
    G1 = E1 / 3
    v = speed / math.sqrt(2)
    cols = dict(
        E_storage=E1,
        E_loss=tan_E * E1,
        G_storage=G1,
        G_loss=0.2 * G1,
        k_p=np.full_like(E1, math.sqrt(2)),
        k_h=np.ones_like(E1),
        radius=R,
        mass=4 / 3 * math.pi * R**3 * 7800,
        v_normal=v,
        v_tangential=v,
        spin=np.zeros_like(E1),
    )
    return np.stack([cols[k].ravel() for k in FIELDS], axis=1)


def make(method):
    def f(x):
        r = method.simulate(vi.Material(*x[:6]), vi.Scene(*x[6:]), True)
        return jnp.stack([getattr(r, o) for o in OUTPUTS]), r.valid

    def both(x):
        y, valid = f(x)
        return y, valid, jax.jacfwd(lambda q: f(q)[0])(x)

    return jax.jit(jax.vmap(both))


def errors(fn, X):
    y64, valid, J64 = (np.asarray(a) for a in fn(jnp.asarray(X, jnp.float64)))
    y32, valid32, J32 = (np.asarray(a, dtype=np.float64) for a in fn(jnp.asarray(X, jnp.float32)))
    speed = np.hypot(X[:, 8], X[:, 9])
    scale = np.abs(y64)
    scale[:, 2] = np.maximum(scale[:, 2], speed)
    scale[:, 3] = np.maximum(scale[:, 3], speed / X[:, 6])
    val_err = np.abs(y32 - y64) / scale
    with np.errstate(divide="ignore", invalid="ignore"):
        el64 = J64 * X[:, None, :] / scale[:, :, None]
        el32 = J32 * X[:, None, :] / scale[:, :, None]
    grad_err = np.nanmax(np.abs(el32 - el64), axis=2)
    ok = valid.astype(bool) & valid32.astype(bool)
    finite = np.isfinite(y32).all(1) & np.isfinite(J32).all((1, 2))
    return val_err, grad_err, ok, finite


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n", type=int, default=24, help="cells per axis")
    ap.add_argument("--plot", default="docs/stability_map.png")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    methods = {"closed form": vi.ClosedForm(), "numerical rtol 1e-6": vi.Numerical()}
    planes = {"(tan_E, |v|)": plane_tanE_v(args.n), "(E', R)": plane_E_R(args.n)}
    results = {}
    fns = {m: make(method) for m, method in methods.items()}  # one compile per method and dtype
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPU cores; {args.n} x {args.n} cells per plane\n"
    )
    print(
        "| plane | method | valid cells | non-finite f32 | max value err | median value err | "
        "cells value err > 1e-4 | "
        "max gradient err | median gradient err | cells gradient err > 1e-3 | worst observable |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for pname, (A, B, X, ax_a, ax_b) in planes.items():
        for mname, method in methods.items():
            fn = fns[mname]
            val_err, grad_err, ok, finite = errors(fn, X)
            results[(pname, mname)] = (val_err, grad_err, ok, A, B, ax_a, ax_b)
            v, g = val_err[ok].max(1), grad_err[ok].max(1)
            worst = OUTPUTS[int(np.argmax(val_err[ok].max(0)))]
            print(
                f"| {pname} | {mname} | {int(ok.sum())} of {ok.size} | {int((~finite).sum())} | "
                f"{v.max():.1e} | "
                f"{np.median(v):.1e} | {int((v > 1e-4).sum())} | {g.max():.1e} | "
                f"{np.median(g):.1e} | "
                f"{int((g > 1e-3).sum())} | {worst} |"
            )
    for (pname, mname), (val_err, grad_err, ok, A, B, ax_a, ax_b) in results.items():
        g = np.where(ok, grad_err.max(1), np.nan).reshape(A.shape)
        v = np.where(ok, val_err.max(1), np.nan).reshape(A.shape)
        i, j = np.unravel_index(np.nanargmax(g), g.shape)
        print(
            f"{pname} {mname}: worst gradient error {g[i, j]:.1e} at {ax_a[0]} = {ax_a[1][i]:.3g}, "
            f"{ax_b[0]} = {ax_b[1][j]:.3g}; worst value error {np.nanmax(v):.1e}"
        )
    if args.plot:
        plot(results, args.plot)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viscoimpact_jax._io import atomic_savefig

    keys = list(results)
    planes = list(dict.fromkeys(k[0] for k in keys))
    methods = list(dict.fromkeys(k[1] for k in keys))
    fig, axes = plt.subplots(
        len(planes),
        2 * len(methods),
        figsize=(4.2 * 2 * len(methods), 3.8 * len(planes)),
        constrained_layout=True,
        squeeze=False,
    )
    for r, pname in enumerate(planes):
        for c, mname in enumerate(methods):
            val_err, grad_err, ok, A, B, ax_a, ax_b = results[(pname, mname)]
            for k, (err, what) in enumerate(((val_err, "values"), (grad_err, "gradients"))):
                ax = axes[r, 2 * c + k]
                e = np.where(ok, err.max(1), np.nan).reshape(A.shape)
                im = ax.pcolormesh(
                    ax_b[1],
                    ax_a[1],
                    np.log10(np.maximum(e, 1e-17)),
                    vmin=-9,
                    vmax=-1,
                    cmap="magma_r",
                    shading="nearest",
                )
                ax.set_xscale("log")
                if ax_a[0].startswith("E'"):
                    ax.set_yscale("log")
                ax.set_xlabel(ax_b[0])
                ax.set_ylabel(ax_a[0])
                ax.set_title(f"{mname}: float32 {what}", fontsize=9)
    fig.colorbar(
        im, ax=axes, label="log10 max error of float32 vs float64 (masked: outside the domain)"
    )
    atomic_savefig(fig, path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
