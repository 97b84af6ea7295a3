"""Bootstrap error bars of a rate-dependent fit: refits of resampled rows (cases), vmapped in
chunks.

Each resample draws the rows with replacement; every refit is the fit's own Levenberg-Marquardt
solve from the fit's optimum, its iterations on the host around one compiled evaluation of all the
chunk's refits, each on its own rows (``_evaluate_resamples``). A chunk of CHUNK refits is one
program, whatever the resample.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .._compile.programs import solve_on_host
from .._problem.errors import FitInputError
from .._sampling.intervals import Intervals, summarize
from .._solver.solvers import RESULTS, LevenbergMarquardt
from .._solver.trust_region import evaluate
from .fit import SHARED, _residuals_and_report

CHUNK = 50


@functools.partial(jax.jit, static_argnames=("param", "method", "observables"))
def _evaluate_resamples(Z, rows, shared, *, param, method, observables):
    """One Levenberg-Marquardt evaluation of refit i at Z[i] on its rows ``rows`` (a tree of (B,
    ...) arrays), for the host loop: ((H, g, cost), (r, J^T, aux)) per refit."""

    def one(z, d):
        return evaluate(
            lambda zz: _residuals_and_report(
                zz, {**d, **shared}, param=param, method=method, observables=observables
            ),
            z,
            True,
        )

    return jax.vmap(one)(Z, rows)


def _resampled(data, picks):
    """The per-row data of ``data`` (``host_data``'s arrays, on the host) at the rows ``picks`` (B,
    n): one tree of (B, ...) arrays; a row's values sit on its last axis."""
    per_row = {k: v for k, v in data.items() if k not in SHARED}
    return jax.tree_util.tree_map(lambda a: np.moveaxis(np.asarray(a)[..., picks], -2, 0), per_row)


def rate_bootstrap(
    res, n: int = 100, seed: int = 0, max_steps: int = 50, tol: float = 1e-10
) -> Intervals:
    """Bootstrap intervals of the rate-dependent fit ``res`` (a ``RateFitResult``): n refits of rows
    resampled with replacement (module docstring). Returns ``Intervals`` (method "bootstrap-cases")
    over the model's free parameters."""
    if n < 2:
        raise FitInputError(f"n = {n} must be >= 2")
    st = res.refit
    data, param, observables = st["data"], st["param"], st["observables"]
    host = jax.device_get(data)
    shared = {k: data[k] for k in SHARED}
    n_rows = np.asarray(host["mask"]).shape[1]
    rng = np.random.default_rng(seed)
    codes, values = [], []
    for start in range(0, n, CHUNK):
        b = min(CHUNK, n - start)
        # a full chunk: one program for every chunk
        picks = rng.integers(0, n_rows, (CHUNK, n_rows))
        rows = jax.device_put(_resampled(host, picks))

        def evaluate_at(Z, rows=rows):
            return jax.device_get(
                _evaluate_resamples(
                    Z, rows, shared, param=param, method=res.method, observables=observables
                )
            )

        Z0 = np.broadcast_to(st["z"], (CHUNK, st["z"].size)).copy()
        sol = solve_on_host(
            evaluate_at,
            Z0,
            host,
            tol,
            observables=observables,
            optimizer=LevenbergMarquardt(),
            max_steps=max_steps,
            n_priors=0,
        )
        codes.append(np.asarray(sol.result)[:b])
        values.append(
            np.stack(
                [
                    np.asarray(param.flat_values(jax.numpy.asarray(z), host["fixed"]))
                    for z in np.asarray(sol.z)[:b]
                ]
            )
        )
    code, v = np.concatenate(codes), np.concatenate(values)
    ok = RESULTS.converged(code)
    samples = {name: v[ok, i] for i, name in enumerate(param.free)}
    return summarize(samples, "bootstrap-cases", n, float(ok.mean()), {"chunk": CHUNK})
