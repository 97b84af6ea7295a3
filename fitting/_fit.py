"""The inverse problem: fit E', E'', G', G'', k_p to impacts with an optax loop (jitted end to end)."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

import viscoimpact_jax as vi
from viscoimpact_jax._numerics import reverse_via_forward

from . import _lm
from ._data import Impacts
from ._lm import LevenbergMarquardt, sum_of_squares, value_and_tangents
from ._loss import all_sigma_given, pack_data, predictions, residuals, weighted
from ._transforms import PARAMETERS, Parameterisation

DEPENDENCE_ROWS = 16  # rows of the first structural-dependence check (fit)
POLISH_STEPS = 5  # Gauss-Newton steps after an optax optimiser (see _solve)
NULL_RTOL = 1e-9  # eigenvalues below NULL_RTOL * max are treated as zero (undetermined directions)


@dataclasses.dataclass(frozen=True)
class LBFGS:
    """optax.lbfgs() with its zoom line search, in the same jitted loop as any optax optimiser; with the closed
    form its result is polished by at most POLISH_STEPS Gauss-Newton steps. Slower end to end than
    ``LevenbergMarquardt`` (the default) with the nonlinear methods: the default fit of data/impacts.csv took
    361 s against 30 s (README, "Fitting")."""


class ClosedFormBiasWarning(UserWarning):
    """A fit with the closed form: the paper's approximation, biased on rebounds of the nonlinear equations."""


CLOSED_FORM_WARNING = (
    "the closed form is the paper's equal-work approximation of Eqs. (25), (53); fitted to rebounds of the "
    "nonlinear equations it misstates the moduli (E'' by +170 % at tan_E = 0.12, with error bars that do not "
    "show it; tests/test_fit_accuracy.py). Use the default --method similarity for measured data.")


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """What the data determine, from J^T J of the weighted residuals in log-parameter space.

    names: the log-parameters analysed (free ones); eigenvalues (ascending) and eigenvectors (columns);
    condition_number: max/min eigenvalue (inf when singular); determined: name -> bool for all five;
    undetermined_combinations / determined_combinations: plain-language statements; warnings: list.
    """

    names: tuple
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    condition_number: float
    determined: dict
    determined_combinations: list
    undetermined_combinations: list
    warnings: list


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of ``fit``. Parameters in Pa (moduli) and - (k_p)."""

    material: vi.Material
    parameters: dict
    std_errors: dict
    correlation: np.ndarray  # over PARAMETERS (NaN rows/cols for fixed or undetermined ones)
    residuals: dict  # observable -> per-row weighted residuals (NaN where not observed)
    predictions: dict  # observable -> per-row predictions
    loss_history: np.ndarray
    loss: float
    converged: bool
    status: str
    identifiability: Identifiability
    fixed: tuple
    n_rows: int
    n_steps: int
    starts: dict  # multi-start: "loss" (n_starts,), "parameters" name -> (n_starts,), "converged"

    @property
    def determined(self) -> dict:
        return self.identifiability.determined

    def to_json(self) -> dict:
        f = lambda v: None if v is None or not np.isfinite(v) else float(v)  # noqa: E731
        return {
            "parameters": {k: float(v) for k, v in self.parameters.items()},
            "std_errors": {k: f(v) for k, v in self.std_errors.items()},
            "determined": {k: bool(v) for k, v in self.determined.items()},
            "fixed": list(self.fixed),
            "converged": bool(self.converged),
            "status": self.status,
            "loss": float(self.loss),
            "n_rows": int(self.n_rows),
            "n_steps": int(self.n_steps),
            "condition_number": f(self.identifiability.condition_number),
            "determined_combinations": self.identifiability.determined_combinations,
            "undetermined_combinations": self.identifiability.undetermined_combinations,
            "warnings": self.identifiability.warnings,
        }


# --- the jitted solver --------------------------------------------------------------------------------

def _residuals_at(z, base, data, observables, method, param):
    """Weighted residuals at the free slots z (a tuple, one array per observable)."""
    return residuals(param.material(z, base, dtype=data["obs"].dtype), data, observables, method)


def _loss_fn(z, base, data, observables, method, param):
    r = _residuals_at(z, base, data, observables, method, param)
    n = jnp.maximum(jnp.sum(data["mask"]), 1)
    return 0.5 * sum_of_squares(r) / n


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _loss_jit(z, base, data, *, observables, method, param):
    """The loss as its own jitted function: traced once however often the optimiser calls it."""
    if isinstance(method, vi.Numerical):
        # the integrator's while_loop differentiates in forward mode: gradient = J^T r over the <= 5 slots
        f = lambda zz, b, d: _loss_fn(zz, b, d, observables, method, param)[None]  # noqa: E731
        return reverse_via_forward(f)(z, base, data)[0]
    return _loss_fn(z, base, data, observables, method, param)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "optimizer", "max_steps", "progress"))
def _solve(z0, base, data, tol, *, observables, method, param, optimizer, max_steps, progress=None):
    """Minimise from each row of z0 (vmapped multi-start); returns z, loss, grad norm, steps, history,
    converged (|grad| < tol for an optax optimiser; see ``_lm.solve`` for the LM)."""
    if isinstance(optimizer, LevenbergMarquardt):
        rfun = functools.partial(_residuals_at, base=base, data=data, observables=observables, method=method,
                                 param=param)
        one = lambda z: _lm.solve(rfun, z, jnp.sum(data["mask"]), tol, max_steps, optimizer)  # noqa: E731
        if z0.shape[0] == 1:  # unbatched: the solver's lax.cond then skips the Jacobian on rejected steps
            return jax.tree_util.tree_map(lambda a: a[None], one(z0[0]))
        return jax.vmap(one)(z0)
    fun = functools.partial(_loss_jit, base=base, data=data, observables=observables, method=method, param=param)
    lbfgs = isinstance(optimizer, LBFGS)
    opt = optax.lbfgs() if lbfgs else optax.with_extra_args_support(optimizer)
    vg = optax.value_and_grad_from_state(fun) if lbfgs else jax.value_and_grad(fun)

    def one(z_init):
        # carry: (z, optimiser state, step, loss history, last evaluated point, its |grad|)
        def step(carry):
            z, state, k, hist, _, _ = carry
            value, grad = vg(z, state=state) if lbfgs else vg(z)
            gnorm = jnp.linalg.norm(grad)
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=fun)
            z_new = optax.apply_updates(z, updates)
            if progress is not None:  # filtered on the host: under vmap a lax.cond would run both branches
                jax.debug.callback(lambda kk, vv: progress(kk, vv) if int(kk) % 25 == 0 else None, k, value)
            return z_new, state, k + 1, hist.at[k].set(value), z, gnorm

        def cond(carry):
            _, _, k, _, _, gnorm = carry
            return (k == 0) | ((k < max_steps) & (gnorm >= tol))

        hist = jnp.full((max_steps,), jnp.nan, dtype=z_init.dtype)
        init = (z_init, opt.init(z_init), jnp.asarray(0), hist, z_init, jnp.asarray(jnp.inf, z_init.dtype))
        z_last, _, k, hist, z_eval, gnorm_eval = jax.lax.while_loop(cond, step, init)
        # Stopped on tolerance: return the point whose gradient passed; else the latest iterate.
        z = jnp.where(gnorm_eval < tol, z_eval, z_last)
        value, grad = jax.value_and_grad(fun)(z)
        gnorm = jnp.linalg.norm(grad)
        return z, value, gnorm, k, hist, jnp.isfinite(value) & (gnorm < tol)

    return jax.vmap(one)(z0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _jacobian_parts(z, base, data, *, observables, method, param):
    """J^T of the weighted residuals w.r.t. the free slots, observable by observable (a tuple of (k, n_rows)
    arrays; forward mode, the k tangents batched on the leading axis), with the residuals and the
    predictions at z (tuples of (n_rows,) arrays)."""
    def f(zz):
        pred, _ = predictions(param.material(zz, base, dtype=data["obs"].dtype), data, observables, method)
        return weighted(pred, data), pred
    (r, pred), (T, _) = value_and_tangents(f, z)
    return T, r, pred


def _log_params(z, base, param):
    p = param.parameters(z, base)
    return jnp.log(jnp.stack([jnp.asarray(p[n], dtype=z.dtype) for n in PARAMETERS]))


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "rows"))
def _slot_dependence(z, base, data, *, observables, method, param, rows=None):
    """Whether each free slot moves any weighted residual at z, (k,) bool (structural dependence); on the
    first ``rows`` rows only when given (a slot that moves those moves the whole set)."""
    if rows is not None:
        data = jax.tree_util.tree_map(lambda a: a[..., :rows], data)
    T, _, _ = _jacobian_parts(z, base, data, observables=observables, method=method, param=param)
    return jnp.any(jnp.stack([jnp.any(t != 0, axis=1) for t in T]), axis=0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _at_optimum(z, Z, base, data, *, observables, method, param):
    """Everything the report needs at the optimum z, in one call and few arrays (each transferred array
    costs ~20 us): J^T (k, n_obs * n_rows), the residuals (n_obs * n_rows,) and predictions (n_obs, n_rows),
    observable by observable; d log(parameter) / d z (5, k); the parameters in PARAMETERS order at z (5,)
    and at every point of Z (5, ...)."""
    T, r, pred = _jacobian_parts(z, base, data, observables=observables, method=method, param=param)
    at_z, starts = (_parameters_jit(zz, base, param=param) for zz in (z, Z))
    return {"JT": jnp.concatenate(T, axis=1), "r": jnp.concatenate(r), "pred": jnp.stack(pred),
            "dlogp_dz": jax.jacfwd(_log_params)(z, base, param),
            "parameters": jnp.stack([at_z[n] for n in PARAMETERS]),
            "starts": jnp.stack([starts[n] for n in PARAMETERS])}


@functools.partial(jax.jit, static_argnames=("param",))
def _parameters_jit(Z, base, *, param):
    """The five parameters at every point of Z (..., k), each an array (...) of Z's dtype."""
    flat = Z.reshape(-1, Z.shape[-1])
    out = jax.vmap(lambda zz: {n: jnp.asarray(v, zz.dtype) for n, v in param.parameters(zz, base).items()})(flat)
    return {n: v.reshape(Z.shape[:-1]) for n, v in out.items()}


def _parameters_batch(Z, base, *, param):
    """The five parameters at every point of Z (..., k): dict name -> array (...), in PARAMETERS order
    (a jitted function returns its dict keys sorted)."""
    out = _parameters_jit(Z, base, param=param)
    return {n: out[n] for n in PARAMETERS if n in out}


@jax.jit
def _contact_times(material, scene):
    return vi.simulate(material, scene, tangential=False, throw=False).contact_time


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _grid_losses(Z, base, data, *, observables, method, param):
    """Loss at every point of Z (starts x grid points x slots), NaN-free: non-finite losses become inf."""
    f = lambda z: _loss_fn(z, base, data, observables, method, param)  # noqa: E731
    L = jax.vmap(jax.vmap(f))(Z)
    return jnp.where(jnp.isfinite(L), L, jnp.inf)


def _for_values(method):
    """The method for a program of loss values only (no derivatives): Similarity with its stages unrolled, which
    compiles about as fast as the looped variant without derivatives and runs 6x faster (docs/accuracy.md)."""
    return dataclasses.replace(method, unroll_stages=True) if isinstance(method, vi.Similarity) else method


def _ran_off(z, z0, param):
    """A start whose log-slot moved by more than e^RUNAWAY from z0 went off along a flat direction (bool, ...).
    Works on host arrays and on traced ones."""
    log_slots = np.array([s.startswith("log_") for s in param.free])
    return (abs(z - z0)[..., log_slots] > RUNAWAY).any(axis=-1)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param", "optimizer", "max_steps", "progress"))
def _local_fit(Z0, ran_off, base, data, tol, *, observables, method, param, optimizer, max_steps, progress=None):
    """The local fit from each row of Z0 in one device call: ``_solve``; a start whose log-slot moved by more
    than RUNAWAY (or flagged in ``ran_off``) gets an infinite loss; an optax result that passed its test is
    polished (the polished point is kept only where it passes too), for the closed form only
    (through the numerical method the polish doubled the compile time: 44 -> 73 s in the test suite; pass
    ``optimizer=LevenbergMarquardt()`` there for the same test); the report (``_at_optimum``) at the start
    with the lowest loss."""
    z, loss, gnorm, steps, hist, conv = _solve(Z0, base, data, tol, observables=observables, method=method,
                                               param=param, optimizer=optimizer, max_steps=max_steps,
                                               progress=progress)
    runaway = _ran_off(z, Z0, param) | ran_off
    loss = jnp.where(runaway | ~jnp.isfinite(loss), jnp.inf, loss)
    if not isinstance(optimizer, LevenbergMarquardt) and not isinstance(method, vi.Numerical):
        # at most POLISH_STEPS trust-region Gauss-Newton steps, with the LM's xtol test: with J^T J's condition
        # number ~1e9 (stiff materials, where k_p and G' trade, Eq. 46) L-BFGS can pass |grad| < tol ~1e-6
        # away from the optimum
        zp, lp, gp, kp, _, cp = _solve(z, base, data, tol, observables=observables, method=method, param=param,
                                       optimizer=LevenbergMarquardt(), max_steps=POLISH_STEPS)
        use = jnp.isfinite(loss) & conv & cp
        z = jnp.where(use[:, None], zp, z)
        loss, gnorm, steps = jnp.where(use, lp, loss), jnp.where(use, gp, gnorm), steps + jnp.where(use, kp, 0)
    report = _at_optimum(z[jnp.argmin(loss)], z, base, data, observables=observables, method=method, param=param)
    return {"z": z, "loss": loss, "gnorm": gnorm, "steps": steps, "hist": hist, "converged": conv,
            "runaway": runaway, "report": report}


# grid of the tangential slots around each start: (half-width, points); tan_G over its whole range
GRID = {"log_G": (2.0 * math.log(10.0), 33)}
K_P_GRID = np.geomspace(0.5, 4.0, 10)  # the plausible range of k_p (Hertz: 1; the paper's example: sqrt(2))
TAN_G_GRID = (0.02, 0.1, 0.3, 0.6, 0.9)
GRID_CANDIDATES = 3
EXPLORE_ROWS = 200  # rows used to rank the candidates (a random subset of larger data sets)
EXPLORE_STEPS = 150  # optimiser steps per candidate while ranking (L-BFGS and optax optimisers)
EXPLORE_STEPS_LM = 30  # the same for Levenberg-Marquardt, which converges in 5-10 steps where L-BFGS needs ~100
RUNAWAY = 20.0  # a log-slot that moved by more than e^20 from its start went off along a flat direction
NORMAL_OBSERVABLES = ("restitution", "contact_time")


def _globalize(z0s, impacts, base, data, observables, method, param, tol, optimizer):
    """Move each start into the right basin before the local fit (the tangential observables oscillate with
    omega_s / omega_x, Eq. 70, so the loss has many local minima in G' and k_p):

    1. fit the normal slots (E', tan_E; with k_p E' fixed by the contact times) to the normal observables,
       which determine them uniquely (Eqs. 39, 41, 78);
    2. evaluate the full loss on a grid of the tangential slots (G' over +-2 decades around each start, k_p over
       its plausible range 0.5-4 at fixed k_p E', tan_G over (0, 1)) and start from the best grid points.
    Returns candidates (n_starts, c, k): the start itself, the start after step 1, then the best grid points.
    Each candidate is fitted locally and each start keeps its best, so the result is never worse than
    the plain local fit from the start."""
    free = list(param.free)
    raw = np.asarray(z0s)[:, None, :]  # the plain start stays a candidate: never worse than a local fit
    normal_obs = tuple(o for o in observables if o in NORMAL_OBSERVABLES)
    normal_slots = [s for s in ("log_E", "logit_tan_E") if s in free]
    if normal_obs and normal_slots:
        # k_p held at the base value here (the normal data fix only k_p E'); each start's own k_p is restored
        # below at the same k_p E'. The tangential slots do not enter the normal observables.
        data_n = pack_data(impacts, normal_obs)
        idx = [free.index(s) for s in normal_slots]
        zn = _solve(z0s[:, idx], base, data_n, jnp.asarray(tol), observables=normal_obs, method=method,
                    param=param.with_free(normal_slots),
                    optimizer=optimizer if isinstance(optimizer, LevenbergMarquardt) else LBFGS(), max_steps=300)[0]
        z0s = np.array(z0s)
        z0s[:, idx] = np.asarray(zn)
        if "log_E" in normal_slots and "log_k_p" in free:
            z0s[:, free.index("log_E")] += float(base["log_k_p"]) - z0s[:, free.index("log_k_p")]
        z0s = jnp.asarray(z0s)
    axes = []
    for slot in free:
        if slot in GRID:
            half, n = GRID[slot]
            axes.append((slot, np.linspace(-half, half, n), "offset"))
        elif slot == "logit_tan_G":
            axes.append((slot, np.log(np.asarray(TAN_G_GRID) / (1 - np.asarray(TAN_G_GRID))), "absolute"))
        elif slot == "log_k_p":
            axes.append((slot, np.log(K_P_GRID), "absolute"))
    if len(axes) == 0 or len(normal_obs) == len(observables):
        return jnp.asarray(np.concatenate([raw, np.asarray(z0s)[:, None, :]], axis=1))
    mesh = np.meshgrid(*[a[1] for a in axes], indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)  # (P, n_axes)
    Z = np.repeat(np.asarray(z0s)[:, None, :], len(pts), axis=1)  # (S, P, k)
    for j, (slot, _, kind) in enumerate(axes):
        i = free.index(slot)
        old = Z[:, :, i].copy()
        Z[:, :, i] = pts[None, :, j] + (old if kind == "offset" else 0.0)
        if slot == "log_k_p" and "log_E" in free:  # keep k_p E' (set by the contact times) fixed
            Z[:, :, free.index("log_E")] -= Z[:, :, i] - old
    L = np.asarray(_grid_losses(jnp.asarray(Z), base, data, observables=observables, method=_for_values(method),
                                param=param))
    # candidates: the best grid point for each grid value of the first axis (k_p when free, else G'), so that
    # near-degenerate basins along it are all tried; then the overall best ones
    lead = next((j for j, a in enumerate(axes) if a[0] == "log_k_p"), 0)
    groups = [np.flatnonzero(pts[:, lead] == v) for v in np.unique(pts[:, lead])]
    per_group = np.stack([g[np.argmin(L[:, g], axis=1)] for g in groups], axis=1)  # (S, n_groups)
    overall = np.argsort(L, axis=1)[:, :GRID_CANDIDATES]
    order = np.concatenate([per_group, overall], axis=1)
    cand = Z[np.arange(Z.shape[0])[:, None], order]  # (S, n_groups + GRID_CANDIDATES, k)
    return jnp.asarray(np.concatenate([raw, np.asarray(z0s)[:, None, :], cand], axis=1))


# --- initial values -----------------------------------------------------------------------------------

def default_initial(impacts: Impacts, fix: dict, tie_poisson) -> dict:
    """A data-driven start: tan_E from the mean restitution (Eq. 39'), k_p E' from the contact times
    (contact_time scales as (k_p E')^(-2/5) at fixed tan_E), G' = E'/3, tan_G = 0.2, k_p = sqrt(2)."""
    obs = impacts.observed
    k_p = fix.get("k_p", math.sqrt(2.0))
    tan_E = fix.get("tan_E", 0.1)
    if "restitution" in obs and np.any(~np.isnan(obs["restitution"])) and "tan_E" not in fix:
        kx = float(np.nanmean(obs["restitution"]))
        tan_E = min(max(math.pi / 3 * (1 - kx) / (1 + kx), 0.003), 0.3)  # Eq. (39')
    E1 = fix.get("E_storage", 1e7)
    if "contact_time" in obs and np.any(~np.isnan(obs["contact_time"])) and "E_storage" not in fix:
        K0 = 1e7 * k_p
        m0 = vi.Material(K0 / k_p, tan_E * K0 / k_p, K0 / k_p / 3, 0.0, k_p)
        sc = vi.Scene(impacts.radius, impacts.mass, impacts.v_normal)
        tau0 = np.asarray(_contact_times(m0, sc))
        ratio = np.nanmedian(tau0 / obs["contact_time"])
        E1 = K0 * ratio**2.5 / k_p
    params = {"E_storage": E1, "E_loss": tan_E * E1, "k_p": k_p}
    G1 = E1 / 3.0 if tie_poisson is None else E1 / (2 * (1 + tie_poisson))
    G1 = fix.get("G_storage", G1)
    params.update(G_storage=G1, G_loss=fix.get("tan_G", 0.2) * G1)
    if "E_loss" in fix:
        params["E_loss"] = fix["E_loss"]
        params["E_storage"] = max(params["E_storage"], fix["E_loss"] / 0.25)
    if "G_loss" in fix:
        params["G_loss"] = fix["G_loss"]
        params["G_storage"] = max(params["G_storage"], fix["G_loss"] / 0.5)
    return params


# --- identifiability ----------------------------------------------------------------------------------

_PRETTY = {"E_storage": "E'", "E_loss": "E''", "G_storage": "G'", "G_loss": "G''", "k_p": "k_p"}


def _combination_text(v, names) -> str:
    """A direction in log-parameter space as a monomial, e.g. (1, 1, -1) -> E'*E''/k_p."""
    v = np.asarray(v) / np.max(np.abs(v))
    v = v * np.sign(v[np.argmax(np.abs(v))])
    power = lambda n, c: _PRETTY[n] if abs(abs(c) - 1) < 1e-4 else f"{_PRETTY[n]}^{abs(c):.3g}"  # noqa: E731
    num = [power(n, c) for n, c in zip(names, v) if c > 1e-6]
    den = [power(n, c) for n, c in zip(names, v) if c < -1e-6]
    text = "*".join(num) or "1"
    return text + ("/" + ("*".join(den) if len(den) == 1 else "(" + "*".join(den) + ")") if den else "")


def identifiability(J_theta, names, structural_zero, fixed) -> Identifiability:
    JTJ = J_theta.T @ J_theta
    lam, vec = np.linalg.eigh(JTJ) if JTJ.size else (np.zeros(0), np.zeros((0, 0)))
    lam_max = float(lam.max()) if lam.size else 0.0
    null = lam <= NULL_RTOL * lam_max if lam.size else np.zeros(0, bool)
    cond = float(lam_max / lam.min()) if lam.size and lam.min() > 0 else math.inf
    determined = {p: False for p in PARAMETERS}
    null_vecs = vec[:, null] if lam.size else np.zeros((0, 0))
    for i, n in enumerate(names):
        determined[n] = not (null_vecs.shape[1] and np.any(np.abs(null_vecs[i]) > 1e-4))
    undetermined, determined_combos, warnings = [], [], []
    for k in range(null_vecs.shape[1]):
        undetermined.append(f"{_combination_text(null_vecs[:, k], names)} is not determined by the data")
    # determined simple combinations: single parameters, products and ratios of pairs in the row space
    row_space = vec[:, ~null] if lam.size else np.zeros((0, 0))
    for n in names:
        if determined[n]:
            determined_combos.append(_PRETTY[n])
    basis = []
    if null_vecs.shape[1]:
        for (i, a), (j, b) in itertools.combinations(enumerate(names), 2):
            if determined[a] or determined[b]:
                continue
            for sign, text in ((1, f"{_PRETTY[a]}*{_PRETTY[b]}"), (-1, f"{_PRETTY[b]}/{_PRETTY[a]}" if a.endswith("storage") else f"{_PRETTY[a]}/{_PRETTY[b]}")):
                u = np.zeros(len(names))
                u[i], u[j] = 1.0, float(sign) if sign > 0 else -1.0
                u /= np.linalg.norm(u)
                in_rows = row_space.size and np.linalg.norm(u - row_space @ (row_space.T @ u)) < 1e-5
                if in_rows and np.linalg.matrix_rank(np.array(basis + [u]), tol=1e-6) > len(basis):
                    basis.append(u)
                    determined_combos.append(text)
    for n in structural_zero:
        warnings.append(f"{_PRETTY[n]} ({n}): no observed column depends on it; left at its initial value")
    if undetermined:
        warnings.append("the data determine only " + (", ".join(determined_combos) or "no combination")
                        + "; " + "; ".join(undetermined) + ". Fix a parameter (--fix) or add observations.")
    if null_vecs.shape[1] == 0 and cond > 1e12:
        warnings.append(f"J^T J is ill-conditioned (condition number {cond:.3g}): error bars are unreliable")
    for n in fixed:
        if n in determined:
            determined[n] = False
    return Identifiability(tuple(names), lam, vec, cond, determined, determined_combos, undetermined, warnings)


# --- the public entry point ---------------------------------------------------------------------------

def fit(impacts: Impacts, *, method=None, init=None, fix=None, tie_poisson=None, optimizer=None,
        max_steps: int = 500, tol: float = 1e-10, n_starts: int = 1, seed: int = 0, progress=None,
        globalize: bool | None = None) -> FitResult:
    """Fit the material to ``impacts``; see the module and README for the model of the data.

    Args:
        impacts: ``Impacts`` (from ``load_impacts`` or ``Impacts.from_arrays``).
        method: ``Similarity()`` (default: the nonlinear Eqs. 25 and 53), ``Numerical(...)`` (the same
            equations, adaptively integrated) or ``ClosedForm()`` (the paper's approximation; biased on
            measured data, see CLOSED_FORM_WARNING).
        init: starting values, a dict of parameter -> value or a ``Material``; default: data-driven.
        fix: parameter -> value to hold (E_storage, E_loss, G_storage, G_loss, k_p, tan_E, tan_G, k_h).
        tie_poisson: nu, to tie G' = E' / (2 (1 + nu)).
        optimizer: ``fitting.LevenbergMarquardt()`` (default: a trust-region Gauss-Newton solver on the
            residuals' Jacobian), ``fitting.LBFGS()`` (optax L-BFGS; with the closed form its result is
            polished by at most 5 Gauss-Newton steps), or any optax GradientTransformation. The default was
            picked by end-to-end time (``LBFGS``).
        max_steps, tol: stop after max_steps or when |grad| of the mean loss < tol (in z-space); the LM also
            stops, converged, when its Gauss-Newton step is below its xtol.
        n_starts: > 1 runs a vmapped multi-start around init (log-uniform over two decades) and keeps the best.
        progress: optional callable(step, loss), called every 25 steps from inside the jitted loop.
        globalize: before the local fit, move each start into the best basin (``_globalize``: the normal
            slots from the normal observables, then a grid over G', k_p, tan_G; about 14 local fits per
            start). False: plain local fits. None (default): True for Similarity and the closed form, False for
            the numerical method (whose compile time makes the extra stages cost minutes).
    """
    method = vi.Similarity() if method is None else method
    optimizer = LevenbergMarquardt() if optimizer is None else optimizer
    if isinstance(method, vi.ClosedForm):
        warnings.warn(CLOSED_FORM_WARNING, ClosedFormBiasWarning, stacklevel=2)
    if isinstance(method, vi.Numerical):  # forward mode throughout (see _solve)
        method = dataclasses.replace(method, mode="forward")
    if isinstance(method, vi.Similarity):  # a fit's time goes into compiling (Similarity.unroll_stages)
        method = dataclasses.replace(method, unroll_stages=False)
    fix = dict(fix or {})
    param = Parameterisation.build(fix, tie_poisson)
    observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
    if not observables:
        raise ValueError("no observed values to fit")
    data = pack_data(impacts, observables)
    all_sigma = all_sigma_given(impacts, observables)
    if isinstance(init, vi.Material):
        init = {n: float(getattr(init, n)) for n in PARAMETERS}
    unknown = set(init or {}) - set(PARAMETERS)
    if unknown:
        raise ValueError(f"unknown init keys {sorted(unknown)}; use {', '.join(PARAMETERS)}")
    start = {} if set(init or {}) >= set(PARAMETERS) else default_initial(impacts, fix, tie_poisson)
    start.update({k: float(v) for k, v in (init or {}).items()})
    slots = param.all_slots_from_parameters(start)
    base = jax.device_put({s: np.asarray(v) for s, v in slots.items()})

    # Structural dependence: a slot whose Jacobian column is exactly zero at the start is left alone.
    dtype = data["obs"].dtype  # float64 under x64, else float32; host arrays below avoid eager device ops
    z_full = np.asarray([slots[s] for s in param.free], dtype)
    # (the closed form has the same structure as the numerical method, and compiles in a fraction of the time)
    check = functools.partial(_slot_dependence, z_full, base, data, observables=observables,
                              method=vi.ClosedForm(), param=param)
    dependence = np.asarray(check(rows=DEPENDENCE_ROWS))  # the first rows settle it when every slot matters
    if not dependence.all():
        dependence = np.asarray(check())
    used = [s for s, d in zip(param.free, dependence) if d]
    unused_slots = [s for s in param.free if s not in used]
    param_used = param.with_free(used)
    slot_params = {"log_E": ["E_storage"], "logit_tan_E": ["E_loss"], "log_G": ["G_storage"],
                   "logit_tan_G": ["G_loss"], "log_k_p": ["k_p"]}
    structural_zero = [p for s in unused_slots for p in slot_params[s]]
    if not used:
        raise ValueError("no free parameter affects the observed columns")

    z0 = np.asarray([slots[s] for s in param_used.free], dtype)
    if n_starts > 1:
        rng = np.random.default_rng(seed)
        spread = np.where([s.startswith("log_") for s in param_used.free], math.log(10.0), 2.0)
        offsets = rng.uniform(-1.0, 1.0, (n_starts - 1, z0.size)) * spread
        z0s = np.concatenate([z0[None], z0[None] + offsets], axis=0).astype(dtype)
    else:
        z0s = z0[None]
    if globalize is None:
        globalize = not isinstance(method, vi.Numerical)
    # Exploration (globalize): candidates per start, short local fits on at most EXPLORE_ROWS rows; each start
    # keeps its best candidate, which is then fitted to all rows.
    data_x, impacts_x = data, impacts
    if globalize and impacts.n_rows > EXPLORE_ROWS:
        rows = np.random.default_rng(seed).choice(impacts.n_rows, EXPLORE_ROWS, replace=False)
        impacts_x = impacts.subset(np.sort(rows))
        data_x = pack_data(impacts_x, observables)
    explore_steps = EXPLORE_STEPS_LM if isinstance(optimizer, LevenbergMarquardt) else EXPLORE_STEPS
    cands = (np.asarray(_globalize(z0s, impacts_x, base, data_x, observables, method, param_used, tol, optimizer))
             if globalize else z0s[:, None, :])
    tol_arr = np.asarray(tol, dtype)
    n_s, n_c, k = cands.shape
    local = functools.partial(_local_fit, base=base, data=data, tol=tol_arr, observables=observables, method=method,
                              param=param_used, optimizer=optimizer, max_steps=max_steps, progress=progress)
    implausible_better = np.zeros(n_s, dtype=bool)
    if n_c == 1:  # one candidate per start: one device call fits, polishes and reports
        out = jax.device_get(local(cands[:, 0], np.zeros(n_s, dtype=bool)))
    else:  # rank each start's candidates on the exploration rows, then refine its pick on all rows
        z, loss = _solve(cands.reshape(n_s * n_c, k), base, data_x, tol_arr, observables=observables,
                         method=method, param=param_used, optimizer=optimizer,
                         max_steps=min(max_steps, explore_steps))[:2]
        z, loss = (np.asarray(a).reshape((n_s, n_c) + np.shape(a)[1:]) for a in (z, loss))
        runaway = _ran_off(z, cands, param_used)
        loss = np.where(runaway | ~np.isfinite(loss), np.inf, loss)  # a fit that ran off is no candidate
        sel = np.arange(n_s)
        # k_p outside its plausible range (K_P_GRID) is chosen only when no candidate of that start is inside it:
        # the data often cannot tell k_p from G' (P_x, Eq. 46), and such optima are a trade, not a measurement
        kp = np.asarray(_parameters_batch(jnp.asarray(z), base, param=param_used)["k_p"])
        kp = np.broadcast_to(kp, loss.shape)  # a fixed k_p comes back as a scalar
        plausible = (kp >= K_P_GRID[0]) & (kp <= K_P_GRID[-1])
        any_plausible = np.any(plausible & np.isfinite(loss), axis=1, keepdims=True)
        pick = np.argmin(np.where(plausible | ~any_plausible, loss, np.inf), axis=1)  # each start keeps its best
        lowest = np.argmin(loss, axis=1)
        alt, alt_kp = loss[sel, lowest], kp[sel, lowest]
        implausible_better = alt < loss[sel, pick] * (1 - 1e-9)
        explore_loss = loss[sel, pick]
        out = jax.device_get(local(z[sel, pick], runaway[sel, pick]))
    z, loss, gnorm, steps, hist, conv, runaway = (out[key] for key in
                                                  ("z", "loss", "gnorm", "steps", "hist", "converged", "runaway"))
    loss = np.array(loss)
    finite = np.isfinite(loss)
    best = int(np.argmin(loss))  # as in _local_fit, whose report is at this start's optimum
    converged = bool(finite[best] and conv[best])
    at = out["report"]
    if not finite[best]:
        status = ("every candidate ran off along an undetermined direction (a log-parameter moved by more "
                  f"than e^{RUNAWAY:g}); fix a parameter or add observations" if runaway[best]
                  else "the loss is not finite at any start")
        converged = False
        z_best = cands[best, 0]
        loss[best] = float(_loss_jit(z_best, base, data, observables=observables, method=method, param=param_used))
        at = jax.device_get(_at_optimum(z_best, z, base, data, observables=observables, method=method,
                                        param=param_used))
    elif converged and gnorm[best] < tol:
        status = f"converged: |grad| = {gnorm[best]:.2e} < tol = {tol:g} after {int(steps[best])} steps"
    elif converged:
        status = (f"converged: the Gauss-Newton step is below xtol (|grad| = {gnorm[best]:.2e}, at the rounding "
                  f"floor of this problem) after {int(steps[best])} steps")
    else:
        status = (f"not converged: |grad| = {gnorm[best]:.2e} >= tol = {tol:g} after {int(steps[best])} steps "
                  f"(max_steps = {max_steps})")

    # Covariance (Gauss-Newton) in log-parameter space.
    J_z, r, pred = at["JT"].T, at["r"], at["pred"]
    H = at["dlogp_dz"]  # d log p / dz, (5, k)
    varying = [i for i in range(len(PARAMETERS)) if np.any(H[i] != 0)]
    # free log-parameters: one per slot, the first parameter each slot moves
    free_idx = []
    for k in range(H.shape[1]):
        i = next(i for i in varying if H[i, k] != 0 and i not in free_idx)
        free_idx.append(i)
    T = H[free_idx]  # d theta / dz, square
    J_theta = J_z @ np.linalg.inv(T)
    names = [PARAMETERS[i] for i in free_idx]
    fixed_names = [p for p in PARAMETERS if not any(H[PARAMETERS.index(p)] != 0)]
    ident = identifiability(J_theta, names, structural_zero, [p for p in fixed_names if p not in structural_zero])
    if implausible_better[best]:
        ident.warnings.append(
            f"a lower loss ({alt[best]:.6g} against {explore_loss[best]:.6g}, ranking the start candidates) exists "
            f"at k_p = {alt_kp[best]:.3g}, outside "
            f"the plausible range {K_P_GRID[0]:g}-{K_P_GRID[-1]:g}; it trades k_p against G' (Eq. 46) and was not "
            "chosen. Fix k_p (--fix k_p=...) if it is known.")

    mask = np.asarray(data["mask"])
    n_res = int(mask.sum())
    dof = max(n_res - len(used), 1)
    s2 = 1.0 if all_sigma else float(np.sum(r**2) / dof)
    JTJ = J_z.T @ J_z
    cov_z = s2 * np.linalg.pinv(JTJ, rcond=NULL_RTOL, hermitian=True)
    cov_logp = H @ cov_z @ H.T
    pvals = {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])}
    std, corr = {}, np.full((5, 5), np.nan)
    sd = np.sqrt(np.clip(np.diag(cov_logp), 0, None))
    for i, n in enumerate(PARAMETERS):
        if n in structural_zero or (n not in fixed_names and not ident.determined[n]):
            std[n] = math.nan  # not determined by the data
        elif n in fixed_names:
            std[n] = 0.0  # held fixed (or tied)
        else:
            std[n] = pvals[n] * float(sd[i])
    ok = [i for i, n in enumerate(PARAMETERS) if sd[i] > 0 and ident.determined.get(n, False)]
    for i in ok:
        for j in ok:
            corr[i, j] = cov_logp[i, j] / (sd[i] * sd[j])

    mat = vi.Material(*(np.asarray(v, dtype) for v in at["parameters"]),
                      np.asarray(param_used.fixed_dict.get("k_h", 1.0), dtype))
    rr = r.reshape(pred.shape)
    res = {o: np.where(mask[j], rr[j], np.nan) for j, o in enumerate(observables)}
    pr = {o: pred[j] for j, o in enumerate(observables)}
    starts = {"loss": loss, "converged": conv & np.isfinite(loss),
              "parameters": {n: v for n, v in zip(PARAMETERS, at["starts"])}}
    h = hist[best]
    return FitResult(
        material=mat, parameters=pvals, std_errors=std, correlation=corr, residuals=res, predictions=pr,
        loss_history=h[~np.isnan(h)], loss=float(loss[best]), converged=converged, status=status,
        identifiability=ident, fixed=tuple(p for p in fixed_names if p not in structural_zero),
        n_rows=impacts.n_rows, n_steps=int(steps[best]), starts=starts,
    )
