"""How many fixed steps `Similarity` needs for Eq. (53): accuracy against Numerical(rtol=1e-11) and
cost against the closed form, per step count, in one run.

Run: python benchmarks/bench_similarity_steps.py [--steps 16,20,24,32] [--scenes 80] [--n 1000000]
[--repeat 3]

Accuracy: --scenes seeded scenes of tests/test_similarity.py's grid (benchmarks/similarity_grid.py:
tan_E in [0, 1/3), tan_G in [0, 0.99), G'/E' in [0.05, 5], E' 1e5-1e10 Pa, R 0.1-100 mm, k_p 0.5-4,
k_h 0-2, V0x 0.01-10 m/s, V0y and R omega up to +-3 m/s, x_m / R < 0.5), both contact ends. The
tangential error is |v_tangential_exit - reference| / (|V0y| + R |omega_zi| + V0x), taken with the
INACCURATE flag off (tolerance = inf), so that it is the steps' own error; "flagged" counts the
scenes the default tolerance (1e-6) flags INACCURATE. Cost: microseconds per impact of the full
model (4 outputs) on --n scenes of benchmarks/bench_forward.py's inputs, one flat jit+vmap, best of
--repeat, the closed form timed in the same run and interleaved with the others.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import bench_forward  # noqa: E402
import numpy_model  # noqa: E402
from similarity_grid import grid, unpack  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402


def tangential_exit(method):
    def one(p):
        r = vi.simulate(*unpack(p), method=method, throw=False)
        return r.v_tangential_exit, r.status

    return jax.jit(jax.vmap(one))


def accuracy_rows(P, steps_list):
    speed = np.abs(P[:, 9]) + np.abs(P[:, 6] * P[:, 10]) + P[:, 8]
    stiff = P[:, 2] / P[:, 0] > 2.0
    rows = []
    for end in ("overlap", "force"):
        ref, status = tangential_exit(vi.Numerical(rtol=1e-11, atol=1e-13, contact_end=end))(
            jnp.asarray(P)
        )
        assert (np.asarray(status) == 0).all(), "the reference failed on a scene"
        for steps in steps_list:
            raw, _ = tangential_exit(
                vi.Similarity(contact_end=end, steps=steps, tolerance=math.inf)
            )(jnp.asarray(P))
            _, flags = tangential_exit(vi.Similarity(contact_end=end, steps=steps))(jnp.asarray(P))
            err = np.abs(np.asarray(raw) - np.asarray(ref)) / speed
            rows.append(
                (
                    end,
                    steps,
                    err[~stiff].max(),
                    err.max(),
                    P[np.argmax(err), 2] / P[np.argmax(err), 0],
                    int((np.asarray(flags) != 0).sum()),
                )
            )
    return rows


def cost_rows(steps_list, n, repeat):
    inp = numpy_model.random_inputs(n)
    args = [jax.device_put(inp[k]) for k in bench_forward.KEYS]
    full = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")
    methods = {
        "closed form": vi.ClosedForm(),
        **{f"{s} steps": vi.Similarity(steps=s) for s in steps_list},
    }
    compiled = {
        k: bench_forward.make_jax(full, True, m).lower(*args).compile() for k, m in methods.items()
    }
    best = {k: math.inf for k in methods}
    for _ in range(repeat):  # interleaved, so that a slow spell of the machine is shared
        for k, f in compiled.items():
            best[k] = min(
                best[k], bench_forward.best_of(lambda: jax.block_until_ready(f(*args)), 1)
            )
    return [(k, best[k] / n * 1e6, best[k] / best["closed form"]) for k in methods]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", default="16,20,24,32")
    ap.add_argument("--scenes", type=int, default=80)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    steps_list = [int(s) for s in args.steps.split(",")]
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPU cores; {args.scenes} scenes against "
        "Numerical(rtol=1e-11), "
        f"cost on {args.n:,} impacts\n"
    )
    print(
        "| contact end | steps | worst tangential error, G'/E' <= 2 | worst, G'/E' <= 5 | at G'/E' "
        "| flagged "
        "INACCURATE (tolerance 1e-6) |"
    )
    print("|---|---|---|---|---|---|")
    for end, steps, low, worst, at, flagged in accuracy_rows(grid(args.scenes, seed=7), steps_list):
        print(
            f"| {end} | {steps} | {low:.1e} | {worst:.1e} | {at:.2f} | {flagged} of {args.scenes} |"
        )
    print("\n| full model | us / impact | / closed form |\n|---|---|---|")
    for name, us, ratio in cost_rows(steps_list, args.n, args.repeat):
        print(f"| {name} | {us:.3f} | {ratio:.1f}x |")


if __name__ == "__main__":
    main()
