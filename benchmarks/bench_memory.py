"""Peak memory of `viscoimpact simulate` on large scene files, and of `fit` on a file too large for
it.

    python benchmarks/bench_memory.py [--rows 1e6,1e7] [--gigabytes 2] [--folder /tmp/vi-memory]

Each run is its own process (the CLI, closed form, two outputs), timed whole, its peak RSS read from
the kernel (getrusage of the one child). simulate streams its CSV in chunks
(``fitting._problem.csv``), so its peak should not grow with the file; `fit` holds every row and
refuses more than ``fitting._problem.csv.MAX_FIT_ROWS`` before reading them. Baseline in the same
run: the peak RSS of a bare Python process that imports jax.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MATERIAL = "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414"


def write_scenes(path: Path, rows: int) -> None:
    """``rows`` random scenes in blocks (radius, mass, v_normal, v_tangential, spin)."""
    rng = np.random.default_rng(0)
    with open(path, "w") as f:
        f.write("radius_m,mass_kg,v_normal_mps,v_tangential_center_mps,spin_radps\n")
        for start in range(0, rows, 1_000_000):
            n = min(1_000_000, rows - start)
            R = rng.uniform(0.002, 0.01, n)
            block = np.column_stack(
                [
                    R,
                    4 / 3 * np.pi * R**3 * 7800,
                    rng.uniform(0.2, 2, n),
                    rng.uniform(0, 2, n),
                    rng.uniform(-50, 50, n),
                ]
            )
            np.savetxt(f, block, delimiter=",", fmt="%.6g")


def measured(argv) -> tuple[float, float, int]:
    """(wall seconds, peak RSS of the child in MiB, exit code) of one process."""
    probe = (
        "import resource, subprocess, sys, time\n"
        "t = time.perf_counter()\n"
        "rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, "
        "stderr=subprocess.DEVNULL).returncode\n"
        "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "VISCOIMPACT_CACHE_DIR": "off"}
    out = subprocess.run(
        [sys.executable, "-c", probe, *map(str, argv)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    ).stdout.split()
    return float(out[0]), float(out[1]) / 1024.0, int(out[2])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="1e6,1e7")
    ap.add_argument("--gigabytes", type=float, default=2.0)
    ap.add_argument("--folder", default="/tmp/vi-memory")
    args = ap.parse_args()
    folder = Path(args.folder)
    folder.mkdir(parents=True, exist_ok=True)
    cases = [(f"{int(float(r)):,} rows", int(float(r))) for r in args.rows.split(",") if r]
    if args.gigabytes:
        cases.append((f"{args.gigabytes:g} GB", int(args.gigabytes * 1e9 / 52)))  # ~52 bytes a row
    wall, rss, _ = measured(
        [sys.executable, "-c", "import jax, numpy; jax.numpy.zeros(3).block_until_ready()"]
    )
    print(f"{'run':<34} {'file [MB]':>10} {'wall [s]':>9} {'peak RSS [MiB]':>15} {'exit':>5}")
    print(f"{'bare python + jax (baseline)':<34} {'-':>10} {wall:9.1f} {rss:15.0f} {0:5d}")
    for label, rows in cases:
        csv = folder / f"scenes_{rows}.csv"
        if not csv.exists():
            write_scenes(csv, rows)
        size = csv.stat().st_size / 1e6
        out = folder / "out.csv"
        wall, rss, rc = measured(
            [
                sys.executable,
                "-m",
                "fitting.cli",
                "simulate",
                csv,
                "--material",
                MATERIAL,
                "--out",
                out,
                "--outputs",
                "restitution,contact_time",
                "--quiet",
            ]
        )
        print(f"{'simulate, ' + label:<34} {size:10.0f} {wall:9.1f} {rss:15.0f} {rc:5d}")
        out.unlink(missing_ok=True)
        if rows > 2_000_000:
            wall, rss, rc = measured([sys.executable, "-m", "fitting.cli", "fit", csv, "--quiet"])
            print(f"{'fit (refused), ' + label:<34} {size:10.0f} {wall:9.1f} {rss:15.0f} {rc:5d}")
    print(f"({time.strftime('%Y-%m-%d')}; {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
