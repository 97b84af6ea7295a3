"""Bootstrap error bars: refits of resampled impacts, all in one compiled, vmapped program.

Two kinds (Efron and Tibshirani 1993, ch. 9):
  "cases": each resample draws n rows with replacement; a row drawn c times weighs c in the loss (its
      weighted residuals scale by c^(1/2)). A refit evaluates only the rows its resample draws (about 63 %),
      padded to one width for all resamples of the data (``slots_for``), so that one program serves all.
  "residuals": each resample keeps the rows and sets the observations to the fit's predictions plus
      weighted residuals drawn with replacement among the same observable's, times the row's own scale.
Every refit is a Levenberg-Marquardt solve in the fit's own parameterisation. It starts one Gauss-Newton step
from the point estimate for its resample, a step taken from the fit's Jacobian there with no model evaluation
(``_gauss_newton_starts``), and runs to the fit's own tolerances.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from viscoimpact_jax import _distributed

from ._programs import _loss_fn, _parameters_jit, _residuals_at
from ._solvers import RESULTS, LevenbergMarquardt, Objective
from ._transforms import PARAMETERS

# resamples per device call, rounded up to a multiple of the devices of all processes: one compiled program for
# every chunk (a chunk runs until its slowest refit ends)
CHUNK = 100
# the longest Gauss-Newton step a refit starts from: the first trust radius of its LevenbergMarquardt
START_RADIUS = LevenbergMarquardt().initial_radius


@dataclasses.dataclass(frozen=True)
class Intervals:
    """Error bars of a fit from resampling or sampling.

    method: "bootstrap-cases", "bootstrap-residuals" or "posterior-nuts"; n: resamples (or samples);
    converged_fraction: refits that converged (bootstrap); intervals: parameter -> {"p2.5", "p16", "p50",
    "p84", "p97.5"} [parameter units]; std_errors: parameter -> standard deviation of the refits; correlation:
    (5, 5) over PARAMETERS of the log-parameters (NaN for fixed ones); samples: parameter -> (n_used,) values;
    diagnostics: sampler diagnostics (posterior) or {}."""

    method: str
    n: int
    converged_fraction: float
    intervals: dict
    std_errors: dict
    correlation: np.ndarray
    samples: dict
    diagnostics: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        def num(v):
            return None if not math.isfinite(v) else float(v)
        return {"method": self.method, "n": self.n, "converged_fraction": self.converged_fraction,
                "intervals": {k: {q: num(v) for q, v in d.items()} for k, d in self.intervals.items()},
                "std_errors": {k: num(v) for k, v in self.std_errors.items()},
                "diagnostics": self.diagnostics}


def fitted_friction_unsupported(res, what: str) -> None:
    """NotImplementedError for a result whose friction was fitted (``fit(fit_friction=True)``)."""
    if "friction" in res.parameters and "friction" not in res.fixed:
        raise NotImplementedError(f"{what} of a fit with a fitted friction is not implemented; fix friction "
                                  "(fix={'friction': ...}) to resample the other parameters")


def summarise(samples: dict, method: str, n: int, converged_fraction: float, diagnostics=None) -> Intervals:
    """Percentile intervals, standard deviations and the log-parameter correlation of parameter samples."""
    qs = {"p2.5": 2.5, "p16": 16.0, "p50": 50.0, "p84": 84.0, "p97.5": 97.5}
    intervals = {k: {q: float(np.percentile(v, p)) if v.size else math.nan for q, p in qs.items()}
                 for k, v in samples.items()}
    std = {k: float(np.std(v, ddof=1)) if v.size > 1 else math.nan for k, v in samples.items()}
    # a parameter without samples (friction of a no-slip fit) is a constant: log 1 = 0, no correlation
    size = next(iter(samples.values())).size
    logs = np.stack([np.log(np.maximum(samples[k], 1e-300)) if k in samples else np.zeros(size) for k in PARAMETERS])
    varying = np.array([np.ptp(row) > 0 for row in logs]) if logs.shape[1] > 1 else np.zeros(len(PARAMETERS), bool)
    corr = np.full((len(PARAMETERS), len(PARAMETERS)), np.nan)
    if varying.sum() >= 1:
        c = np.corrcoef(logs[varying])
        corr[np.ix_(varying, varying)] = c
    return Intervals(method, n, converged_fraction, intervals, std, corr, samples, diagnostics or {})


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "max_steps", "xtol"))
def _refits(base, data, batch, tol, *, observables, method, param, max_steps, xtol):
    """The LM refit of every resample in ``batch``: "start" (B, k), the free slots it starts from, "rows"
    (B, m), the rows it uses, "counts" (B, m), their weights (0: a padding slot), and for the residuals
    bootstrap "obs" (B, n_obs, m). A row drawn c times weighs c (its weighted residuals scale by c^(1/2)); a
    cases resample evaluates only the about 63 % of the rows it draws. Returns the RESULTS codes (B,) and the
    five parameters (dict of (B,))."""

    def one(leaves):
        z0, rows, c = leaves["start"], leaves["rows"], leaves["counts"]
        root = jnp.sqrt(c.astype(z0.dtype))
        d = jax.tree_util.tree_map(lambda a: a[..., rows], data)
        d.update(mask=d["mask"] & (c > 0)[None], scale=d["scale"] / jnp.where(c > 0, root, 1.0)[None])
        if "obs" in leaves:
            d["obs"] = leaves["obs"]
        kw = dict(base=base, data=d, observables=observables, method=method, param=param)
        objective = Objective(functools.partial(_residuals_at, **kw), functools.partial(_loss_fn, **kw),
                              jnp.maximum(jnp.sum(d["mask"]), 1))
        sol = LevenbergMarquardt(xtol=xtol).minimise(objective, z0, tol, max_steps)
        return sol.z, sol.result

    z, code = jax.vmap(one)(batch)
    return code, _parameters_jit(z, base, param=param)


def _case_counts(n_rows, rng, n):
    """How often each of n resamples draws each row (n, n_rows)."""
    draws = rng.integers(0, n_rows, (n, n_rows)) + n_rows * np.arange(n)[:, None]  # row numbers, offset per resample
    return np.bincount(draws.ravel(), minlength=n * n_rows).reshape(n, n_rows)


def slots_for(n_rows: int) -> int:
    """Rows per cases refit: the mean number of distinct rows among n_rows draws with replacement (about 63 %),
    plus 6 standard deviations, rounded up to a multiple of 8; one width for every resample and seed of the
    data, so one program serves them all. A resample beyond it (probability about 1e-9) runs its chunk on all
    rows."""
    n = n_rows
    p1, p2 = (1.0 - 1.0 / n) ** n, (1.0 - 2.0 / n) ** n
    mean = n * (1.0 - p1)
    var = max(n * p1 + n * (n - 1) * p2 - n * n * p1 * p1, 0.0)
    return min(n, 8 * math.ceil((mean + 6.0 * math.sqrt(var) + 1.0) / 8.0))


def _case_batch(counts, m):
    """The rows each resample draws, first m of them (padding slots get count 0)."""
    rows = np.argsort(counts == 0, axis=1, kind="stable")[:, :m]
    return {"rows": rows.astype(np.int32), "counts": np.take_along_axis(counts, rows, axis=1).astype(np.int32)}


def _residual_batch(data, pred, r, rng, b):
    """Observations = prediction + a weighted residual of the same observable drawn with replacement, times
    the row's scale; every row once."""
    mask = np.asarray(data["mask"])
    scale = np.asarray(data["scale"])
    obs = np.empty((b,) + mask.shape)
    for j in range(mask.shape[0]):
        pool = r[j][np.isfinite(r[j])]
        draws = rng.choice(pool, size=(b, mask.shape[1])) if pool.size else np.zeros((b, mask.shape[1]))
        obs[:, j] = pred[j][None] - draws * scale[j][None]  # residuals are (predicted - measured) / scale
    n = mask.shape[1]
    return {"rows": np.broadcast_to(np.arange(n, dtype=np.int32), (b, n)), "counts": np.ones((b, n), np.int32),
            "obs": np.where(mask[None], obs, 0.0)}


def _linearization(res, problem):
    """The fit's weighted residuals and their Jacobian at the optimum, if it fitted the same free slots,
    observables and rows as ``problem``, else None: "JT" (k, n_obs * n) over the observed cells (the others, and
    non-finite entries, zeroed), "keep" (n_obs, n), the observed cells, and per row i "P" = J_i^T J_i flattened
    (n, k * k) and "Q" = J_i^T r_i (n, k)."""
    lin = getattr(res, "linearization", None)
    n_obs, n = problem.data["mask"].shape
    k = len(problem.param.free)
    if (lin is None or tuple(lin["free"]) != tuple(problem.param.free) or tuple(lin["observables"]) !=
            tuple(problem.observables) or len(lin["rows"]) != n or lin["JT"].shape != (k, n_obs * n)):
        return None
    keep = np.asarray(problem.data["mask"])
    r = np.where(keep, np.nan_to_num(lin["r"].reshape(n_obs, n), posinf=0.0, neginf=0.0), 0.0)
    J = np.where(keep[None], np.nan_to_num(lin["JT"].reshape(k, n_obs, n), posinf=0.0, neginf=0.0), 0.0)
    P, Q = np.einsum("koi,loi->ikl", J, J).reshape(n, k * k), np.einsum("koi,oi->ik", J, r)
    return {"JT": J.reshape(k, -1), "keep": keep, "P": np.ascontiguousarray(P), "Q": np.ascontiguousarray(Q)}


def _case_normal_equations(lin, counts):
    """H = sum_i c_i J_i^T J_i (b, k, k) and g = sum_i c_i J_i^T r_i (b, k) at the point estimate, for the
    cases resamples with row counts c (b, n)."""
    k = lin["Q"].shape[1]
    c = counts.astype(lin["P"].dtype)  # an integer matrix product would not use BLAS: 6 ms against 0.2 ms
    return (c @ lin["P"]).reshape(-1, k, k), c @ lin["Q"]


def _residual_normal_equations(lin, obs, pred, scale):
    """H = J^T J and g = J^T r (r = (pred - obs) / scale) at the point estimate, for the residuals resamples
    with observations obs (b, n_obs, n)."""
    k = lin["Q"].shape[1]
    r = np.where(lin["keep"][None], np.nan_to_num((pred[None] - obs) / scale[None]), 0.0)
    H = lin["P"].sum(axis=0).reshape(k, k)
    return np.broadcast_to(H, (obs.shape[0], k, k)), r.reshape(obs.shape[0], -1) @ lin["JT"].T


def _gauss_newton_starts(z0, H, g, radius):
    """Each refit's start: the Gauss-Newton step -H^+ g from the point estimate z0 (k,) for its resample, from
    the fit's Jacobian there (``_case_normal_equations``, ``_residual_normal_equations``): no model evaluation.
    The start is then about the step's square away from the refit's optimum, so the refit needs one pass of
    the model fewer (``benchmarks/bench_bootstrap.py``). Directions with an eigenvalue of H below 1e-12 of the
    largest are left alone, as in the refits' own steps; a step that is not finite starts at z0. A step longer
    than ``radius`` (the refit's first trust radius) is shortened to it: along a direction the data barely
    determine, the linear model's step is long and wrong, and the refit's own trust region would not take it
    either (docs/fitting.md, "Calibration")."""
    lam, V = np.linalg.eigh(H)
    kept = lam > 1e-12 * np.maximum(lam[:, -1:], np.finfo(float).tiny)
    c = np.einsum("bkl,bk->bl", V, g)
    step = -np.einsum("bkl,bl->bk", V, np.where(kept, c / np.where(kept, lam, 1.0), 0.0))
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = step * np.minimum(1.0, radius / np.where(norm > 0, norm, 1.0))
    z = np.asarray(z0, float)[None] + step
    return np.where(np.all(np.isfinite(z), axis=1, keepdims=True), z, np.asarray(z0, float)[None])


def bootstrap(impacts, n: int = 1000, kind: str = "cases", seed: int = 0, *, result=None, method=None, fix=None,
              tie_poisson=None, max_steps: int = 30, tol: float = 1e-10, xtol: float = 1e-10) -> Intervals:
    """Bootstrap intervals of the constant-modulus fit: ``n`` refits of resampled impacts in one compiled,
    vmapped program (chunks of CHUNK), each a Levenberg-Marquardt solve from one Gauss-Newton step off the
    point estimate (from the point estimate itself when ``result`` did not fit the same rows and slots).

    Args:
        impacts: ``fitting.Impacts``. n: resamples. kind: "cases" (rows with replacement) or "residuals"
            (the fit's weighted residuals, per observable, with replacement). seed: the resampling seed.
        result: the ``FitResult`` to resample around (default: ``fitting.fit`` with method, fix, tie_poisson);
            pass the fix and tie_poisson it was fitted with.
        max_steps: steps of each refit (``LevenbergMarquardt``).
        tol: its gradient tolerance.
        xtol: its relative step test (default 1e-10, as the fit's; the intervals need far less: 1e-6 moves a
            refit by 1e-6 relative against spreads of order 1e-3-1e-1).
    Returns ``Intervals``: 68 % and 95 % percentile intervals, standard errors, the correlation of the
    log-parameters and the fraction of refits that converged (only those enter the intervals).
    """
    from ._fit import _Problem, fit

    if kind not in ("cases", "residuals"):
        raise ValueError(f"kind must be 'cases' or 'residuals', got {kind!r}")
    if n < 2:
        raise ValueError(f"n = {n} must be >= 2")
    res = result or fit(impacts, method=method, fix=fix, tie_poisson=tie_poisson)
    fitted_friction_unsupported(res, "bootstrap")
    method = res.method
    problem = _Problem.build(impacts, fix, tie_poisson, dict(res.parameters))
    slots = problem.param.all_slots_from_parameters(res.parameters)
    z0 = jnp.asarray([slots[s] for s in problem.param.free], problem.data["obs"].dtype)
    rng = np.random.default_rng(seed)
    pred = np.stack([res.predictions[o] for o in problem.observables])
    r = np.stack([res.residuals[o] for o in problem.observables])
    kept = {k: [] for k in PARAMETERS if k in res.parameters}
    mesh = _distributed.global_mesh()
    size = -(-CHUNK // mesh.devices.size) * mesh.devices.size  # resamples per call: a multiple of the devices
    rows, whole = _distributed.sharded(mesh), _distributed.replicated(mesh)
    static = dict(observables=problem.observables, method=method.for_derivatives(), param=problem.param)
    base_d, data_d, tol_d = _distributed.put_full_tree((problem.base, problem.data, np.asarray(tol, z0.dtype)), whole)
    lin = _linearization(res, problem)
    scale = np.asarray(problem.data["scale"])
    n_rows = problem.data["mask"].shape[1]
    m = slots_for(n_rows)
    pending = []  # every chunk is dispatched before any is fetched: the host builds the next while one runs
    for start in range(0, n, size):
        b = min(size, n - start)
        if kind == "cases":
            counts = _case_counts(n_rows, rng, b)
            batch = _case_batch(counts, m if (counts > 0).sum(axis=1).max() <= m else n_rows)
            normal = lin and _case_normal_equations(lin, counts)
        else:
            batch = _residual_batch(problem.data, pred, r, rng, b)
            normal = lin and _residual_normal_equations(lin, batch["obs"], pred, scale)
        batch["start"] = np.broadcast_to(np.asarray(z0), (b, z0.shape[0])) if lin is None else \
            _gauss_newton_starts(z0, *normal, START_RADIUS)
        batch = {k: np.concatenate([v, np.repeat(v[-1:], size - b, axis=0)]) for k, v in batch.items()}
        batch = {k: v.astype(z0.dtype) if k in ("obs", "start") else v for k, v in batch.items()}
        pending.append((b, _refits(base_d, data_d, _distributed.put_full_tree(batch, rows), tol_d,
                                   max_steps=max_steps, xtol=xtol, **static)))
    converged = 0
    for b, out in pending:
        code, params = _distributed.fetch_full(out)
        ok = RESULTS.converged(code[:b])
        converged += int(ok.sum())
        for k in kept:
            kept[k].append(np.asarray(params[k][:b])[ok])
    samples = {k: np.concatenate(v) for k, v in kept.items()}
    return summarise(samples, f"bootstrap-{kind}", n, converged / n)
