"""simulate_batch at scale: 10^7 scenes in bounded memory, peak RSS measured (VmHWM of
/proc/self/status).

Run: python benchmarks/bench_batch.py [--n 10000000] [--outputs
restitution,contact_time,v_tangential_exit]
       [--method closed-form|numerical] [--chunk-size 131072] [--float32]
Each run is its own process and reads its own high-water mark, VmHWM: Linux carries getrusage's
ru_maxrss across fork and exec, so a run started by a large process (a long pytest session: 2.68 GiB
measured where the job's own peak was 0.99 GiB) would report its parent's peak; ru_maxrss is the
fallback where /proc is missing. The inputs alone (5 float64 arrays) take 40 bytes per scene and the
outputs 8 per output plus 5 (valid, status): 10^7 scenes hold about 0.8 GB of numpy arrays before
JAX allocates anything.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import jax
import numpy as np


def rss_gib() -> float:
    """Peak resident set size of this process [GiB]."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--outputs", default="restitution,contact_time,v_tangential_exit")
    ap.add_argument("--method", default="closed-form")
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--float32", action="store_true")
    args = ap.parse_args(argv)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import viscoimpact_jax as vi

    method = vi.Numerical() if args.method == "numerical" else vi.ClosedForm()
    outputs = tuple(args.outputs.split(","))
    n = args.n
    dtype = np.float32 if args.float32 else np.float64
    rng = np.random.default_rng(0)
    R = rng.uniform(1e-3, 3e-2, n).astype(dtype)
    scenes = vi.Scene(
        R,
        (4 / 3 * np.pi * 7800.0) * R**3,
        rng.uniform(0.01, 10, n).astype(dtype),
        rng.uniform(0, 10, n).astype(dtype),
        rng.uniform(-50, 50, n).astype(dtype),
    )
    material = vi.Material(2e7, 3e6, 7e6, 1.5e6, 1.4)
    rss_inputs = rss_gib()
    # compile on one chunk of the same shape first, so the run time excludes compilation
    from viscoimpact_jax._batch import DEFAULT_CHUNK

    k = min(args.chunk_size or DEFAULT_CHUNK, n)
    t0 = time.perf_counter()
    small = vi.Scene(
        *(
            np.asarray(getattr(scenes, f))[:k]
            for f in ("radius", "mass", "v_normal", "v_tangential", "spin")
        )
    )
    vi.simulate_batch(
        material, small, outputs=outputs, method=method, chunk_size=args.chunk_size, dtype=dtype
    )
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = vi.simulate_batch(
        material, scenes, outputs=outputs, method=method, chunk_size=args.chunk_size, dtype=dtype
    )
    run = time.perf_counter() - t0
    peak = rss_gib()
    print(
        f"jax {jax.__version__}, {jax.device_count()} device(s) ({jax.default_backend()}), "
        f"{os.cpu_count()} CPU cores"
    )
    print(
        "| scenes | method | dtype | outputs | first chunk incl. compile [s] | run [s] | scenes / "
        "s | "
        "RSS after inputs [GiB] | peak RSS [GiB] |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {n:,} | {args.method} | {np.dtype(dtype).name} | {', '.join(outputs)} | {first:.2f} | "
        f"{run:.2f} | "
        f"{n / run:.3e} | {rss_inputs:.2f} | {peak:.2f} |"
    )
    print(
        f"\nvalid: {int(out['valid'].sum()):,} of {n:,}; peak RSS {peak:.2f} GiB "
        f"({'within' if peak <= 2.0 else 'ABOVE'} the 2 GiB budget)"
    )
    return 0 if peak <= 2.0 else 1


if __name__ == "__main__":
    sys.exit(main())
