"""One bootstrap refit inside the compiled program: its resample's weighted residuals, their
normal equations (in chunks of rows where the resample holds more than a chunk), and its
Levenberg-Marquardt loop."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._compile import chunks
from .._compile.objective import _residuals_at
from .._compile.optimum import _log_params
from .._problem.loss import prior_residuals
from .._solver import trust_region as _tr
from .._solver.levenberg_marquardt import levenberg_marquardt, lm_solution


def _resampled_data(rows, counts, obs, data, dtype):
    """The packed data of a resample's slots: its rows (a row drawn c times weighs c: its weighted
    residuals scale by c^(1/2); a slot of count 0 is unobserved) and, for the residuals bootstrap,
    its observations (None: the data's)."""
    root = jnp.sqrt(counts.astype(dtype))
    d = jax.tree_util.tree_map(lambda a: a[..., rows], data)
    scale = d["scale"] / jnp.where(counts > 0, root, 1.0)[None]
    d.update(mask=_observed_slots(rows, counts, data), scale=scale)
    if obs is not None:
        d["obs"] = obs
    return d


def _observed_slots(rows, counts, data):
    """The observed cells of a resample's slots (bool, (n_obs, slots)): the rows' observed cells,
    in slots of count > 0."""
    return data["mask"][..., rows] & (counts > 0)[None]


def _resampled_residuals(piece, base, data, observables, method, param, dtype):
    """The weighted residuals z -> r of a resample's slots ``piece`` (its rows, their counts, for
    the residuals bootstrap its observations)."""
    d = _resampled_data(piece["rows"], piece["counts"], piece.get("obs"), data, dtype)
    return functools.partial(
        _residuals_at, base=base, data=d, observables=observables, method=method, param=param
    )


def resampled_evaluation(leaves, base, data, observables, method, param, size):
    """z -> ((H, g, cost), ()) of one resample (``_refits``' leaves; ``trust_region.evaluate``),
    and its number of residuals. A resample of more than ``size`` slots is evaluated chunk by chunk
    in a ``lax.scan`` (``fitting._compile.chunks``: its slots padded with slots of count 0 to whole
    chunks, the priors' part added once), so that a refit's memory is bounded by the chunk."""
    dtype = leaves["state"].dtype
    observed = _observed_slots(leaves["rows"], leaves["counts"], data)
    n_res = jnp.maximum(jnp.sum(observed), 1).astype(dtype)
    m = leaves["rows"].shape[-1]
    if m <= size:
        fn = _resampled_residuals(leaves, base, data, observables, method, param, dtype)
        return (lambda z: _tr.evaluate(fn, z, False)), n_res
    q = -(-m // size)

    def cut(a):  # (..., m) -> (q, ..., size)
        a = jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, q * size - m)])
        return jnp.moveaxis(a.reshape(a.shape[:-1] + (q, size)), -2, 0)

    pieces = {k: cut(v) for k, v in leaves.items() if k in ("rows", "counts", "obs")}
    quiet = chunks.priors_once(base, 2)[1]

    def priors(z):
        return (prior_residuals(_log_params(z, base, param), base),)

    def evaluate(z):
        def add(total, piece):
            fn = _resampled_residuals(piece, quiet, data, observables, method, param, dtype)
            part, _ = _tr.evaluate(fn, z, False)
            return jax.tree_util.tree_map(jnp.add, total, part), None

        k = z.shape[0]
        zero = (jnp.zeros((k, k), z.dtype), jnp.zeros(k, z.dtype), jnp.zeros((), z.dtype))
        total, _ = jax.lax.scan(add, zero, pieces)
        part, _ = _tr.evaluate(priors, z, False)
        return jax.tree_util.tree_map(jnp.add, total, part), ()

    return evaluate, n_res


def _lm_refit(evaluate, n_res, s0, tol, passes, config, max_steps):
    """The Levenberg-Marquardt refit (the ``levenberg_marquardt`` transformation) from the state s0
    (``trust_region.initial_state`` at its start, or where an earlier round left it) with at most
    ``passes`` more evaluations of the model (``evaluate``: ``resampled_evaluation``'s); from its
    start it stops after the first where the start passes the xtol test. Returns z, the RESULTS
    code, whether it has more to do, and its state: a round that goes on from it runs the
    iterations of one uninterrupted loop."""
    tx = levenberg_marquardt(config, max_steps, n_res)
    x = _tr.xtol_of(config, s0.z.dtype)

    def step(s):
        return tx.update(None, s, s.z, evaluate=evaluate)[1]

    last = s0.k + passes
    s = jax.lax.while_loop(
        lambda s: (s.k < 0) | (_tr.unfinished(s, max_steps, x) & (s.k < last)), step, s0
    )
    sol = lm_solution(s, n_res, tol, config)
    return sol.z, sol.result, _tr.unfinished(s, max_steps, x), s
