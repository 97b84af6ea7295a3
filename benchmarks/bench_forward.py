"""Forward throughput: jit+vmap closed form against a numpy-vectorized version, same process.

Run: python benchmarks/bench_forward.py [--n 1000000] [--repeat 5] [--eager-only]
Prints impacts per second (run time; compile time separately), float64 and float32, the full model,
the normal-only model (restitution, contact_time), and single outputs. "Equal precision": each row
also gives its error against numpy in float64 on the same (rounded) inputs, max over scenes and
outputs of
|out - ref| / max |ref| per output, for numpy's own float32 run as well. Two ways to run the batch:
  - plain: jax.jit(jax.vmap(simulate)) on one flat batch of n scenes;
  - cache-blocked: the kernel of vi.simulate_batch: jit of a fori_loop over blocks of 2^16 scenes,
    each block a jax.vmap of simulate; n is padded to a multiple of the block and the padding is
    charged to the run time.
A last table times eager ``vi.simulate`` calls on one scene (the paper's example), as a script calls
it: the first call and the best of the next ones, against the same model run op by op in the same
run.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import numpy_model  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402
from viscoimpact_jax import _batch


def best_of(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def make_jax(outputs, tangential, method):
    def f(E1, E2, G1, G2, kp, kh, R, m, V, Vy, w):
        r = vi.simulate(
            vi.Material(E1, E2, G1, G2, kp, kh),
            vi.Scene(R, m, V, Vy, w),
            method=method,
            tangential=tangential,
            throw=False,
        )
        return tuple(getattr(r, o) for o in outputs)

    return jax.jit(jax.vmap(f))


def make_blocked(outputs, tangential, n, method):
    """The padded inputs and a function running simulate_batch's kernel on them."""
    block = _batch.DEFAULT_BLOCK
    padded = -(-n // block) * block

    def f(*args):
        mat, sc = vi.Material(*args[:6]), vi.Scene(*args[6:])
        out = _batch._kernel(
            mat, sc, outputs=outputs, method=method, tangential=tangential, n_dev=1, block=block
        )
        return tuple(out[o] for o in outputs)

    return padded, jax.jit(f)


METHODS = {"closed form": vi.ClosedForm(), "Similarity": vi.Similarity()}


KEYS = ("E1", "E2", "G1", "G2", "k_p", "k_h", "R", "m", "V", "vt", "w")


def eager_table(repeat):
    """Eager ``vi.simulate`` of the paper's example, per method: first call and best later call,
    jitted (as simulate runs it) and op by op (the model without jit)."""
    import warnings

    from viscoimpact_jax import _example, _simulate

    warnings.simplefilter("ignore", vi.LargeDeformationWarning)
    material, scene = _example.paper_example()
    print(
        "\n| eager call, one scene | first call [s] | later call, best [s] | op by op, later call, "
        "best [s] |"
    )
    print("|---|---|---|---|")
    for name, method in (
        ("closed form", vi.ClosedForm()),
        ("Similarity", vi.Similarity()),
        ("Numerical", vi.Numerical()),
    ):

        def call():
            jax.block_until_ready(vi.simulate(material, scene, method=method))

        def op_by_op():
            jax.block_until_ready(_simulate._rebound.__wrapped__(material, scene, method, True))

        t0 = time.perf_counter()
        call()
        first = time.perf_counter() - t0
        op_by_op()
        print(
            f"| {name} | {first:.2f} | {best_of(call, repeat):.4f} | "
            f"{best_of(op_by_op, max(2, repeat // 2)):.3f} |"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument(
        "--methods",
        default="closed form,Similarity",
        help="comma-separated: closed form, Similarity (errors are against the numpy closed form, "
        "so "
        "Similarity's column shows how far the nonlinear equations are from it)",
    )
    ap.add_argument("--eager-only", action="store_true", help="only the eager single-scene table")
    args = ap.parse_args(argv)
    if args.eager_only:
        eager_table(args.repeat)
        return
    n = args.n
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, {os.cpu_count()} CPU cores, n = "
        f"{n:,} impacts\n"
    )
    full = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    variants = [
        ("full model (4 outputs)", full, True),
        ("normal only (restitution, contact_time)", ("restitution", "contact_time"), False),
        ("one output: v_tangential_exit", ("v_tangential_exit",), True),
        ("one output: contact_time", ("contact_time",), False),
    ]
    rows = []

    def error(outs, names, ref):
        errs = []
        for o, v in zip(names, outs):
            r = ref[full.index(o)]
            errs.append(np.max(np.abs(np.asarray(v, np.float64)[:n] - r)) / np.max(np.abs(r)))
        return max(errs)

    for dtype in (np.float64, np.float32):
        inp = numpy_model.random_inputs(n, dtype=dtype)
        args_np = [inp[k] for k in KEYS]
        args_jx = [jax.device_put(a) for a in args_np]
        numpy_full = best_of(lambda: numpy_model.closed_form(*args_np), args.repeat)
        numpy_normal = best_of(
            lambda: numpy_model.closed_form(*args_np, tangential=False), args.repeat
        )
        ref = numpy_model.closed_form(*(a.astype(np.float64) for a in args_np))
        numpy_err = error(numpy_model.closed_form(*args_np), full, ref)
        for (label, outputs, tangential), mname in itertools.product(
            variants, args.methods.split(",")
        ):
            method = METHODS[mname]
            f = make_jax(outputs, tangential, method)
            padded, g = make_blocked(outputs, tangential, n, method)
            label_m = f"{mname}: {label}"
            args_pad = [
                jax.device_put(np.concatenate([a, np.full(padded - n, a[-1], a.dtype)]))
                for a in args_np
            ]
            base = numpy_full if tangential else numpy_normal
            for how, fun, xs in (("", f, args_jx), ("cache-blocked, ", g, args_pad)):
                t0 = time.perf_counter()
                compiled = fun.lower(*xs).compile()
                compile_s = time.perf_counter() - t0
                err = error(jax.block_until_ready(compiled(*xs)), outputs, ref)
                run_s = best_of(lambda: jax.block_until_ready(compiled(*xs)), args.repeat)
                rows.append(
                    (
                        np.dtype(dtype).name,
                        how + label_m,
                        compile_s,
                        run_s,
                        n / run_s,
                        n / base,
                        base / run_s,
                        err,
                    )
                )
        rows.append(
            (
                np.dtype(dtype).name,
                "numpy vectorized, full model",
                float("nan"),
                numpy_full,
                n / numpy_full,
                n / numpy_full,
                1.0,
                numpy_err,
            )
        )
        rows.append(
            (
                np.dtype(dtype).name,
                "numpy vectorized, normal only",
                float("nan"),
                numpy_normal,
                n / numpy_normal,
                n / numpy_normal,
                1.0,
                float("nan"),
            )
        )
    print(
        "| dtype | variant | compile [s] | run [s] | impacts/s | numpy impacts/s (same outputs) | "
        "speed-up vs numpy "
        "| error vs numpy float64 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for d, label, c, r, ips, nps, ratio, err in rows:
        cs = "-" if np.isnan(c) else f"{c:.2f}"
        es = "-" if np.isnan(err) else f"{err:.1e}"
        print(f"| {d} | {label} | {cs} | {r:.4f} | {ips:.3e} | {nps:.3e} | {ratio:.2f}x | {es} |")
    by = {(d, lab): r for d, lab, c, r, *_ in rows}
    for d in ("float64", "float32"):
        for how in ("", "cache-blocked, "):
            for mname in args.methods.split(","):
                full_s = by[(d, f"{how}{mname}: full model (4 outputs)")]
                normal_s = by[(d, f"{how}{mname}: normal only (restitution, contact_time)")]
                print(
                    f"\n{d}, {how or 'plain, '}{mname}: normal-only is {full_s / normal_s:.2f}x "
                    "faster than the full model"
                )
                if mname != "closed form" and "closed form" in args.methods:
                    cf_full = by[(d, f"{how}closed form: full model (4 outputs)")]
                    cf_normal = by[
                        (d, f"{how}closed form: normal only (restitution, contact_time)")
                    ]
                    print(
                        f"  {mname} / closed form run time: full model {full_s / cf_full:.1f}x, "
                        f"normal only {normal_s / cf_normal:.1f}x"
                    )
    eager_table(args.repeat)


if __name__ == "__main__":
    main()
