"""Whole-process `viscoimpact fit` against `viscoimpact simulate` of the same rows, by data size.

    python benchmarks/bench_fit_scale.py [--rows 1e3,1e4,1e5] [--folder /tmp/vi-scale]
    python benchmarks/bench_fit_scale.py --profile 1e4   (the fit's time by stage, in-process)
    python benchmarks/bench_fit_scale.py --rows 1e4 --also bootstrap,rate   (and those fits' times)

Rows: random impacts (radius 2-10 mm, steel density, 0.3-2.5 m/s at 15-75 degrees, spin +-50 rad/s)
whose restitution, contact time and tangential exit velocity come from ``Similarity`` at a known
material, with 1 % Gaussian noise recorded in the sigma columns. The fit fixes k_p (the truth's)
and runs the default method and solver; simulate evaluates the same rows with the same method and
outputs. Each run is its own process with its own empty cache (cold, as a first run on a new data
set), timed whole, its peak RSS read from the kernel (``bench_memory.measured``). Printed: wall
times, the fit/simulate ratio, the fit's LM steps (from its JSON) and the peak RSS; the baseline
in the same run is simulate itself.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # as the CLI: the data and the in-process profile
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from bench_memory import measured  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402

TRUTH = dict(E_storage=30e6, E_loss=4.5e6, G_storage=12e6, G_loss=3e6, k_p=math.sqrt(2.0))
OUTPUTS = ("restitution", "contact_time", "v_tangential_exit")
COLUMNS = {
    "restitution": "restitution",
    "contact_time": "contact_time_s",
    "v_tangential_exit": "v_tangential_exit_mps",
}


def write_impacts(path: Path, rows: int, seed: int = 0) -> None:
    """``rows`` impacts with their Similarity rebounds at 1 % noise (module docstring)."""
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.002, 0.01, rows)
    rho = np.full(rows, 7800.0)
    speed = rng.uniform(0.3, 2.5, rows)
    angle = np.radians(rng.uniform(15.0, 75.0, rows))
    V, Vy = speed * np.sin(angle), speed * np.cos(angle)
    spin = rng.uniform(-50.0, 50.0, rows)
    scene = vi.Scene(R, 4 / 3 * np.pi * R**3 * rho, V, Vy, spin)
    r = vi.simulate_batch(vi.Material(**TRUTH), scene, method=vi.Similarity(), outputs=OUTPUTS)
    cols = {"radius_m": R, "density_kgm3": rho, "v_normal_mps": V, "v_tangential_center_mps": Vy}
    cols["spin_radps"] = spin
    for field, col in COLUMNS.items():
        true = np.asarray(r[field])
        cols[col] = true * (1 + 0.01 * rng.standard_normal(rows))
        cols[col + "_sigma"] = 0.01 * np.abs(true)
    header = ",".join(cols)
    np.savetxt(
        path,
        np.column_stack(list(cols.values())),
        delimiter=",",
        header=header,
        comments="",
        fmt="%.10g",
    )


def impacts_file(folder: Path, rows: int) -> Path:
    """The folder's impacts CSV of ``rows`` rows, written unless one with the current header is
    there (a file of an older schema is written again)."""
    csv = folder / f"impacts_{rows}.csv"
    current = csv.exists() and "v_tangential_center_mps" in csv.open().readline()
    if not current:
        write_impacts(csv, rows)
    return csv


# --also: further fits of the same rows, each its own process (its LM steps not counted)
ALSO = {"bootstrap": ["--bootstrap", "100"], "rate": ["--material-model", "kelvin-voigt"]}


def also_fits(folder: Path, rows: int, names) -> dict:
    """Whole-process fits of the rows with the options of each name in ALSO: (wall s, peak MiB,
    exit code)."""
    csv = impacts_file(folder, rows)
    cli = [sys.executable, "-m", "fitting.cli", "fit", csv, "--quiet"]
    fix = ["--fix", f"k_p={TRUTH['k_p']!r}"]
    return {name: measured(cli + fix + ALSO[name]) for name in names}


def whole_process(folder: Path, rows: int) -> dict:
    """simulate and fit of ``rows`` impacts, each a fresh process with an empty cache."""
    csv = impacts_file(folder, rows)
    cli = [sys.executable, "-m", "fitting.cli"]
    material = ",".join(f"{k}={v!r}" for k, v in TRUTH.items())
    out = folder / "simulated.csv"
    sim = measured(
        cli
        + [
            "simulate",
            csv,
            "--material",
            material,
            "--method",
            "similarity",
            "--out",
            out,
            "--outputs",
            ",".join(OUTPUTS),
            "--quiet",
        ]
    )
    result = folder / "fit.json"
    fit = measured(
        cli + ["fit", csv, "--fix", f"k_p={TRUTH['k_p']!r}", "--json", result, "--quiet"]
    )
    steps = json.loads(result.read_text()).get("n_steps") if result.exists() else None
    result.unlink(missing_ok=True)
    return {"rows": rows, "simulate": sim, "fit": fit, "steps": steps}


def profile(rows: int, folder: Path) -> None:
    """The fit's wall time by stage, in this process (stages timed by wrapping their functions):
    a first fit (cold: it compiles), then a second of the same rows (warm)."""
    import fitting
    from fitting._fit import report as report_module
    from fitting._fit import run as run_module
    from fitting._report import goodness, text
    from fitting._report.result import FitResult

    csv = impacts_file(folder, rows)
    spent: dict = {}

    def timed(module, name, label):
        real = getattr(module, name)

        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return real(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.perf_counter() - t

        setattr(module, name, wrapper)

    stages = [
        (run_module, "candidates", "globalization: grid and presolve"),
        (run_module, "rank_candidates", "ranking of the candidates"),
        (run_module, "_on_a_chunk_first", "local solve on one chunk of rows"),
        (run_module, "_local_fit", "local solve (LM) and its report arrays"),
        (report_module, "_optimum", "optimum: report arrays"),
        (report_module, "determined", "covariance and identifiability"),
        (goodness, "assess", "goodness of fit and trend tests"),
    ]
    for module, name, label in stages:
        timed(module, name, label)
    passes = []
    for _ in range(2):  # cold (this process compiles), then warm (nothing left to compile)
        spent.clear()
        t0 = time.perf_counter()
        impacts = fitting.load_impacts(str(csv))
        spent["load the CSV"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        res = fitting.fit(impacts, fix={"k_p": TRUTH["k_p"]})
        total_fit = time.perf_counter() - t1
        t2 = time.perf_counter()
        _ = res.slip_check
        spent["slip check (first read)"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        text.table(res), text.quality(res), text.verdict(res)
        spent["text report"] = time.perf_counter() - t3
        spent["fit() in all"] = total_fit
        passes.append(dict(spent))
    print(f"profile of a fit of {rows:,} rows ({res.n_steps} LM steps, {res.status})")
    print("| stage | cold [s] | warm [s] |")
    print("|---|---|---|")
    for label in passes[0]:
        print(f"| {label} | {passes[0][label]:.2f} | {passes[1].get(label, 0.0):.2f} |")
    assert isinstance(res, FitResult)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="1e3,1e4,1e5")
    ap.add_argument("--folder", default=os.path.join(tempfile.gettempdir(), "vi-scale"))
    ap.add_argument("--profile", default=None, help="rows of an in-process profile by stage")
    ap.add_argument("--also", default="", help="further fits to time: " + ",".join(ALSO))
    args = ap.parse_args()
    folder = Path(args.folder)
    folder.mkdir(parents=True, exist_ok=True)
    if args.profile:
        profile(int(float(args.profile)), folder)
        return
    print(
        "| rows | simulate [s] | fit [s] | fit / simulate | LM steps | peak RSS fit [MiB] | "
        "peak RSS simulate [MiB] | fit exit |"
    )
    print("|---|---|---|---|---|---|---|---|")
    also = [a for a in args.also.split(",") if a]
    extra = {}
    for r in (int(float(v)) for v in args.rows.split(",")):
        row = whole_process(folder, r)
        (ts, ms, _), (tf, mf, rc) = row["simulate"], row["fit"]
        print(
            f"| {r:,} | {ts:.1f} | {tf:.1f} | {tf / ts:.1f}x | {row['steps']} | {mf:.0f} | "
            f"{ms:.0f} | {rc} |"
        )
        extra[r] = (ts, also_fits(folder, r, also))
    if also:
        print("\n| rows | fit with | wall [s] | / simulate | peak RSS [MiB] | exit |")
        print("|---|---|---|---|---|---|")
        for r, (ts, fits) in extra.items():
            for name, (t, m, rc) in fits.items():
                opts = " ".join(ALSO[name])
                print(f"| {r:,} | `{opts}` | {t:.1f} | {t / ts:.1f}x | {m:.0f} | {rc} |")
    print(f"({time.strftime('%Y-%m-%d')}; {os.cpu_count()} cores; cold: an empty cache per run)")


if __name__ == "__main__":
    main()
