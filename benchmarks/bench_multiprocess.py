"""Whole-process wall time of `viscoimpact simulate` on one process against two processes
(jax.distributed on 127.0.0.1), both measured in this run on the same machine, and whether the two
outputs agree.

Each row is the time from launch until every process has exited, as a user waits for it (JAX start,
compile, CSV parsing and writing included). One process gets 2 host CPU devices; each of the two
processes gets 2 as well, the layout of tests/test_multiprocess.py. On a 2-core machine, two
processes share the same cores, so no speed-up is expected: the rows measure the overhead of the
distributed runtime, the gathers and the split CSV reading.

Run: python benchmarks/bench_multiprocess.py [--rows 200003] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pandas as pd

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))
from multiprocess_worker import OUTPUTS, scenes  # noqa: E402

MATERIAL = (
    "E_storage=2e6,E_loss=4e5,G_storage=6.666666666666667e5,G_loss=1.3333333333333334e5,"
    "k_p=1.4142135623730951"
)
ENV = dict(
    os.environ,
    XLA_FLAGS="--xla_force_host_platform_device_count=2",
    JAX_PLATFORMS="cpu",
    PYTHONPATH=ROOT,
    VISCOIMPACT_CACHE_DIR="off",
)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _command(csv, out, extra=()):
    return [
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
        ",".join(OUTPUTS),
        "--quiet",
        *extra,
    ]


def run(n_processes: int, csv: str, out: str) -> float:
    """Seconds from launch until all ``n_processes`` processes exited (each must exit 0)."""
    if n_processes == 1:
        commands = [_command(csv, out)]
    else:
        coordinator = f"127.0.0.1:{_port()}"
        commands = [
            _command(
                csv,
                out,
                [
                    "--coordinator",
                    coordinator,
                    "--num-processes",
                    str(n_processes),
                    "--process-id",
                    str(i),
                ],
            )
            for i in range(n_processes)
        ]
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            c, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        for c in commands
    ]
    errors = [p.communicate()[1] for p in procs]
    wall = time.perf_counter() - t0
    for p, err in zip(procs, errors):
        if p.returncode != 0:
            raise SystemExit(f"a process exited {p.returncode}:\n{err[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=200_003)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        csv = os.path.join(d, "scenes.csv")
        s = scenes(a.rows)
        pd.DataFrame(
            {
                "radius_m": s["radius"],
                "mass_kg": s["mass"],
                "v_normal_mps": s["v_normal"],
                "v_tangential_center_mps": s["v_tangential"],
                "spin_radps": s["spin"],
            }
        ).to_csv(csv, index=False)
        outs = {n: os.path.join(d, f"out{n}.csv") for n in (1, 2)}
        times = {n: [] for n in outs}
        for _ in range(a.repeat):
            for n, out in outs.items():
                times[n].append(run(n, csv, out))
        one, two = pd.read_csv(outs[1]), pd.read_csv(outs[2])
        same_shape = one.shape == two.shape and list(one.columns) == list(two.columns)
        worst = (
            float(
                np.max(
                    np.abs(two.to_numpy(float) - one.to_numpy(float))
                    / np.maximum(np.abs(one.to_numpy(float)), 1e-300)
                )
            )
            if same_shape
            else float("nan")
        )
    print(
        f"viscoimpact simulate, {a.rows:,} scenes, outputs {','.join(OUTPUTS)}; closed form; "
        f"{os.cpu_count()} CPU cores; best of {a.repeat}"
    )
    print(f"{'processes':>10} {'devices':>8} {'wall [s]':>9} {'vs 1 process':>13}")
    for n in outs:
        print(f"{n:>10} {2 * n:>8} {min(times[n]):>9.2f} {min(times[n]) / min(times[1]):>12.2f}x")
    print(
        f"outputs: {'same rows and columns' if same_shape else 'DIFFERENT SHAPES'}; largest "
        "relative "
        f"difference {worst:.1e}"
    )


if __name__ == "__main__":
    main()
