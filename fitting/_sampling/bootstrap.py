"""Bootstrap error bars: refits of resampled impacts, all in one compiled, vmapped program.

Two kinds (Efron and Tibshirani 1993, ch. 9):
  "cases": each resample draws n rows with replacement; a row drawn c times weighs c in the loss
  (its
      weighted residuals scale by c^(1/2)). A refit evaluates only the rows its resample draws
      (about 63 %), padded to one width for all resamples of the data (``slots_for``), so that one
      program serves all.
  "residuals": each resample keeps the rows and sets the observations to the fit's predictions plus
      weighted residuals drawn with replacement among the same observable's, times the row's own
      scale.
Every refit is a Levenberg-Marquardt solve in the fit's own parameterization, run to the fit's own
tolerances. It starts one Gauss-Newton step from the point estimate for its resample, a step taken
from the fit's Jacobian there with no model evaluation (``_gauss_newton_starts``), and from there at
the minimum of its resample's Taylor polynomial (``fitting._sampling.taylor_start``), which on many
rows already passes the refit's xtol test. The refits then run in rounds of the same program
(``_refit_all``): one evaluation each, then the unfinished ones gathered into full chunks, each
round going on from where the one before stopped.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import threadpoolctl

from viscoimpact_jax import _distributed

from .._compile import chunks as _chunks
from .._compile.optimum import _parameters_jit
from .._compile.programs import evaluate_each
from .._compile.variants import for_batched_derivatives, for_derivatives
from .._fit import _Problem, fit
from .._problem.errors import FitInputError
from .._problem.transforms import PARAMETERS
from .._solver import trust_region as _tr
from .._solver.solvers import RESULTS, LevenbergMarquardt
from . import taylor_start as _taylor_start
from .intervals import Intervals, fitted_friction_unsupported, summarize
from .refit import _lm_refit, resampled_evaluation
from .resample import (
    _case_batch,
    _case_counts,
    _case_normal_equations,
    _gauss_newton_starts,
    _linearization,
    _residual_batch,
    _residual_normal_equations,
    slots_for,
)

# resamples per device call, rounded up to a multiple of the devices of all processes: one compiled
# program for every chunk (a chunk runs until its slowest refit ends); fewer where the rows are
# many, so that a chunk holds at most CHUNK_CELLS resampled rows (its memory is bounded by them)
CHUNK = 100
CHUNK_CELLS = 100 * 2000


def refits_per_chunk(n_rows: int, devices: int = 1) -> int:
    """The resamples of one device call for data of n_rows rows: CHUNK, or as many as CHUNK_CELLS
    rows allow (at least one per device), a multiple of ``devices``."""
    size = max(1, min(CHUNK, CHUNK_CELLS // max(n_rows, 1)))
    return -(-size // devices) * devices


# the longest Gauss-Newton step a refit starts from: the first trust radius of its
# LevenbergMarquardt
START_RADIUS = LevenbergMarquardt().initial_radius
# False: every refit starts one Gauss-Newton step from the point estimate, without the Taylor model
# (benchmarks/bench_bootstrap.py times both)
TAYLOR_STARTS = True
# numpy's BLAS threads while the bootstrap runs (``_blas_on_one_thread``); None leaves them as they
# are (benchmarks/bench_bootstrap.py times both)
BLAS_THREADS = 1


@functools.partial(
    jax.jit, static_argnames=("observables", "method", "param", "max_steps", "xtol", "chunk_rows")
)
def _refits(
    base, data, batch, tol, passes, *, observables, method, param, max_steps, xtol, chunk_rows
):
    """The Levenberg-Marquardt refit (``_lm_refit``) of every resample in ``batch``: "state" (B, W),
    where it starts or stopped (``trust_region.packed``), "rows" (B, m), the rows it uses, "counts"
    (B, m), their weights (0: a padding slot), and for the residuals bootstrap "obs" (B, n_obs, m).
    A cases resample evaluates only the about 63 % of the rows it draws. A refit evaluates the model
    at most ``passes`` more times (traced: one program for every round of ``_refit_all``). Returns
    the RESULTS codes (B,), the five parameters (dict of (B,)), whether each refit has more to do,
    and the refits' states, packed. A resample of more than ``chunk_rows`` slots is evaluated in
    chunks of them (``refit.resampled_evaluation``)."""
    config = LevenbergMarquardt(xtol=xtol)

    def one(leaves):
        evaluate, n_res = resampled_evaluation(
            leaves, base, data, observables, method, param, chunk_rows
        )
        like = _tr.initial_state(
            jnp.zeros(len(param.free), leaves["state"].dtype), max_steps, config
        )
        z, code, more, s = _lm_refit(
            evaluate, n_res, _tr.unpacked(leaves["state"], like), tol, passes, config, max_steps
        )
        return z, code, more, _tr.packed(s)

    z, code, more, state = jax.vmap(one)(batch)
    return code, _parameters_jit(z, base, param=param), more, state


def _padded(batch, size):
    """The batch with its last resample repeated up to ``size`` (one program for every chunk)."""
    return {
        k: np.concatenate([v, np.repeat(v[-1:], size - len(v), axis=0)]) for k, v in batch.items()
    }


def _unfinished(batches, index, outputs):
    """The refits of a round (``batches``, with their indices among all refits, and the round's
    ``outputs``) that have more to do: per width of "rows" (every chunk has the same but one that
    drew more distinct rows than ``slots_for``), their indices and their batch, with the states
    where the round left them."""
    groups = {}
    for idx, c, (_, _, more, state) in zip(index, batches, outputs):
        lanes = np.flatnonzero(more)
        if lanes.size:
            part = {k: v[lanes] for k, v in c.items()}
            part["state"] = state[lanes]
            groups.setdefault(c["rows"].shape[1], []).append((idx[lanes], part))
    for parts in groups.values():
        yield (
            np.concatenate([p[0] for p in parts]),
            {k: np.concatenate([p[1][k] for p in parts]) for k in parts[0][1]},
        )


class _Calls:
    """The refits' device calls: one compiled program (``_refits``) for every chunk of every round,
    the data on every device, each chunk split over them (``size`` resamples, a multiple of the
    devices of all processes)."""

    def __init__(self, problem, static, dtype, tol, max_steps, xtol):
        mesh = _distributed.global_mesh()
        self.size = refits_per_chunk(problem.data["mask"].shape[1], mesh.devices.size)
        self.rows, whole = _distributed.sharded(mesh), _distributed.replicated(mesh)
        self.base, self.data, self.tol = _distributed.put_full_tree(
            (problem.base, problem.data, np.asarray(tol, dtype)), whole
        )
        self.static = dict(static, max_steps=max_steps, xtol=xtol, chunk_rows=_chunks.CHUNK_ROWS)
        self.config = LevenbergMarquardt(xtol=xtol)

    def started(self, batch):
        """``_chunk``'s batch with each refit's "start" replaced by the loop's state before its
        first evaluation (packed)."""
        rest = {k: v for k, v in batch.items() if k != "start"}
        state = _tr.initial_state(batch["start"], self.static["max_steps"], self.config, xp=np)
        return dict(rest, state=_tr.packed(state, np))

    def dispatch(self, batch, passes):
        """Start the refits of ``batch`` (asynchronous: the host builds the next chunk
        meanwhile)."""
        return _refits(
            self.base,
            self.data,
            _distributed.put_full_tree(_padded(batch, self.size), self.rows),
            self.tol,
            np.int32(passes),
            **self.static,
        )

    @staticmethod
    def fetch(call, batch):
        """The outputs of a dispatched call, for the resamples of ``batch`` (on the host)."""
        return jax.tree_util.tree_map(
            lambda a: np.asarray(a)[: len(batch["rows"])], _distributed.fetch_full(call)
        )


def _chunk(kind, data, lin, taylor, z0, rng, b, m):
    """b resamples of ``kind`` (``_refits``' batch): their rows and counts (and observations), each
    started one Gauss-Newton step from z0 (at z0 without ``lin``), and from there at the minimum of
    its Taylor polynomial where there is a ``taylor`` model (``_taylor_start``)."""
    table, pred, r, scale = data
    n_rows = table["mask"].shape[1]
    if kind == "cases":
        counts = _case_counts(n_rows, rng, b)
        batch = _case_batch(counts, m if (counts > 0).sum(axis=1).max() <= m else n_rows)
        normal = lin and _case_normal_equations(lin, counts)
    else:
        batch = _residual_batch(table, pred, r, rng, b)
        normal = lin and _residual_normal_equations(lin, batch["obs"], pred, scale)
    batch["start"] = (
        np.broadcast_to(np.asarray(z0), (b, z0.shape[0]))
        if lin is None
        else _gauss_newton_starts(z0, *normal, START_RADIUS)
    )
    if taylor is not None:
        moments = (
            taylor.moments(counts=counts)
            if kind == "cases"
            else taylor.moments(obs=batch["obs"], pred=pred, scale=scale)
        )
        batch["start"] = _taylor_start.refined_starts(
            taylor.surrogate(kind), moments, batch["start"], START_RADIUS
        )
    return {k: v.astype(z0.dtype) if k in ("obs", "start") else v for k, v in batch.items()}


def _refit_all(calls, chunks, max_steps):
    """Every refit of ``chunks`` (``_chunk``'s), in rounds of one compiled program; returns their
    RESULTS codes and parameters, how many refits round 1 left unfinished, and the number of rounds.
    Round 1 gives each refit one evaluation of the model, at its start, which on many rows already
    passes the xtol test (the Taylor starts). Each later round gathers the unfinished refits into
    full chunks and gives them twice the passes of the round before, from where they stopped, and a
    round whose refits fit in one chunk runs them to the end. A chunk runs until its slowest refit
    ends: so a few late refits do not set the cost of every chunk."""
    batches, index, out, n = [], [], [], 0
    for batch in chunks:
        batches.append(calls.started(batch))
        index.append(n + np.arange(len(batch["rows"])))
        n += len(batch["rows"])
        out.append(calls.dispatch(batches[-1], 1))
    code, params = None, {}
    passes, rounds, first_left = 1, 1, None
    while True:
        fetched = [calls.fetch(o, b) for o, b in zip(out, batches)]
        for idx, (c, p, _, _) in zip(index, fetched):
            code = np.zeros(n, c.dtype) if code is None else code
            code[idx] = c
            for k, v in p.items():
                params.setdefault(k, np.zeros(n, v.dtype))[idx] = v
        groups = list(_unfinished(batches, index, fetched))
        left = sum(len(lanes) for lanes, _ in groups)
        first_left = left if first_left is None else first_left
        if not left:
            return code, params, first_left, rounds
        passes, rounds = (2 * passes if left > calls.size else max_steps + 1), rounds + 1
        batches, index, out = [], [], []
        for lanes, batch in groups:
            for i in range(0, len(lanes), calls.size):
                batches.append({k: v[i : i + calls.size] for k, v in batch.items()})
                index.append(lanes[i : i + calls.size])
                out.append(calls.dispatch(batches[-1], passes))


def _taylor_model(z0, problem, static):
    """The refits' cubic model of the weighted residuals at z0 (``fitting._sampling.taylor_start``),
    from the model's Jacobian at the ``_taylor_start.stencil`` points over every row, from the fit's
    evaluation program."""
    dtype = np.asarray(z0).dtype
    # O(h^2) truncation against O(eps / h^2) rounding in the third derivatives
    h = float(np.finfo(dtype).eps) ** 0.25
    Z = _taylor_start.stencil(np.asarray(z0, float), h).astype(dtype)
    # the observables' residuals and tangents; the priors' (the last leaves) are left out of the
    # model
    ends = [
        tuple(leaves[:-1] for leaves in out[1][:2])
        for out in evaluate_each(Z, problem.base, problem.data, **static)
    ]
    r, JT = (tuple(np.concatenate(leaf) for leaf in zip(*parts)) for parts in zip(*ends))
    keep = np.asarray(problem.data["mask"]).reshape(-1)
    cells_r = np.concatenate([np.asarray(x, float) for x in r], axis=1)  # (P, n_obs * n)
    cells_J = np.concatenate([np.asarray(x, float) for x in JT], axis=2)  # (P, k, n_obs * n)
    cells_r = np.where(keep[None], np.nan_to_num(cells_r, posinf=0.0, neginf=0.0), 0.0)
    cells_J = np.where(keep[None, None], np.nan_to_num(cells_J, posinf=0.0, neginf=0.0), 0.0)
    return _taylor_start.TaylorStarts(
        np.asarray(z0, float), cells_r[0], cells_J, h, np.asarray(problem.data["mask"])
    )


def _blas_on_one_thread():
    """A context in which numpy's BLAS runs on one thread (threadpoolctl). The host builds each
    chunk's starts (matrix products of the resamples' counts) while the device runs the previous
    chunk on the same cores: a multithreaded BLAS's threads then wait for work by spinning, and take
    those cores from the refits (``benchmarks/bench_bootstrap.py``: docs/fitting.md, "Cost")."""
    return threadpoolctl.threadpool_limits(BLAS_THREADS, user_api="blas")


def bootstrap(
    impacts,
    n: int = 1000,
    kind: str = "cases",
    seed: int = 0,
    *,
    result=None,
    method=None,
    fix=None,
    tie_poisson=None,
    max_steps: int = 30,
    tol: float = 1e-10,
    xtol: float = 1e-10,
) -> Intervals:
    """Bootstrap intervals of the constant-modulus fit: ``n`` refits of resampled impacts in one
    compiled, vmapped program (chunks of ``refits_per_chunk``), each a Levenberg-Marquardt solve
    from its Taylor start (module docstring; from the point estimate itself when ``result`` did not
    fit the same rows and slots).

    Args:
        impacts: ``fitting.Impacts``. n: resamples. kind: "cases" (rows with replacement) or
            "residuals" (the fit's weighted residuals, per observable, with replacement). seed: the
            resampling seed.
        result: the ``FitResult`` to resample around (default: ``fitting.fit`` with method, fix,
            tie_poisson); pass the fix and tie_poisson it was fitted with.
        max_steps: steps of each refit (``LevenbergMarquardt``).
        tol: its gradient tolerance.
        xtol: its relative step test (default 1e-10, as the fit's; the intervals need far less: 1e-6
            moves a refit by 1e-6 relative against spreads of order 1e-3-1e-1).
    Returns ``Intervals``: 68 % and 95 % percentile intervals, standard errors, the correlation of
    the log-parameters and the fraction of refits that converged (only those enter the intervals);
    its diagnostics hold "refits_in_second_round", the refits that one evaluation at their start
    left unfinished, and "rounds", the rounds of ``_refit_all``.
    """
    if kind not in ("cases", "residuals"):
        raise FitInputError(f"kind must be 'cases' or 'residuals', got {kind!r}")
    if n < 2:
        raise FitInputError(f"n = {n} must be >= 2")
    res = result or fit(impacts, method=method, fix=fix, tie_poisson=tie_poisson)
    fitted_friction_unsupported(res, "bootstrap")
    method = res.method
    problem = _Problem.build(
        impacts, fix, tie_poisson, dict(res.parameters), constraints=res.constraints
    )
    problem = problem.holding({h["slot"]: h["z"] for h in res.held.values()})
    slots = problem.param.all_slots_from_parameters(res.parameters)
    z0 = jnp.asarray([slots[s] for s in problem.param.free], problem.data["obs"].dtype)
    rng = np.random.default_rng(seed)
    pred = np.stack([res.predictions[o] for o in problem.observables])
    r = np.stack([res.residuals[o] for o in problem.observables])
    static = dict(
        observables=problem.observables,
        method=for_derivatives(method, problem.impacts.n_rows),
        param=problem.param,
    )
    lin = _linearization(res, problem)
    # the Taylor model is the observables' residuals': with priors, the refits start from the
    # Gauss-Newton step
    use_taylor = (
        TAYLOR_STARTS
        and lin is not None
        and not problem.priors
        and _taylor_start.TaylorStarts.fits(problem.data["mask"].size, z0.shape[0])
    )
    with _blas_on_one_thread():
        taylor = _taylor_model(z0, problem, static) if use_taylor else None
        calls = _Calls(
            problem,
            dict(static, method=for_batched_derivatives(method)),
            z0.dtype,
            tol,
            max_steps,
            xtol,
        )
        n_rows = problem.data["mask"].shape[1]
        m = slots_for(n_rows)
        data = (problem.data, pred, r, np.asarray(problem.data["scale"]))
        chunks = (
            _chunk(kind, data, lin, taylor, z0, rng, min(calls.size, n - i), m)
            for i in range(0, n, calls.size)
        )
        code, params, left, rounds = _refit_all(calls, chunks, max_steps)
    ok = RESULTS.converged(code)
    samples = {k: params[k][ok] for k in PARAMETERS if k in res.parameters}
    return summarize(
        samples,
        f"bootstrap-{kind}",
        n,
        float(ok.mean()),
        {"refits_in_second_round": left, "rounds": rounds},
    )
