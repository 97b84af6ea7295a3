"""Globalization: move each start into the right basin before the local fit.

The tangential observables oscillate with omega_s / omega_x (Eq. 70) and k_p trades against G' in
P_x (Eq. 46), so the loss has many local minima in G' and k_p. Each start becomes a set of
candidates:

1. the start itself (so the result is never worse than a plain local fit);
2. the start after fitting its normal slots (E', tan_E, with k_p E' fixed by the contact times) to
   the normal observables, which determine them uniquely (Eqs. 39, 41, 78): on the host where the
   method gives its ``normal_curves`` (``_normal_optimum``), else by a Levenberg-Marquardt presolve;
3. the best points of a grid over the tangential slots: G' over +-``g_decades`` around the start,
   k_p over its plausible range (at fixed k_p E'), tan_G over (0, 1); one per k_p value (or, with
   k_p fixed, per G' value: the local minima along G' first, at most ``lead_candidates``), then the
   overall best. The grid's losses come from ``Globalization.grid_method``, the closed form by
   default: the grid only proposes candidates, so a fast approximation of the fit's model serves
   there.

Every candidate gets a short local fit through the fit's own method on at most ``explore_rows``
rows; each start keeps its best candidate with a plausible k_p (an implausible one only when no
other is left) for the full local fit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

import viscoimpact_jax as vi

from .._compile.programs import _grid_losses, ran_off, solve_starts
from .._compile.variants import for_values
from .._problem.loss import host_data, pack_data
from .._problem.transforms import TAN_MAX

NORMAL_OBSERVABLES = ("restitution", "contact_time")


@dataclasses.dataclass(frozen=True)
class Globalization:
    """Every grid and threshold of the globalization (module docstring); ``fit(...,
    globalization=...)``.

    g_decades, g_points: the grid of G' around each start, +-g_decades decades in g_points points.
    k_p_range, k_p_points: the plausible range of k_p (Hertz: 1; the paper's example: sqrt(2)) and
    its grid
        (geometric). A fitted k_p outside the range is warned about; a candidate outside it is
        chosen only when no candidate inside is left.
    tan_G_grid: tan_G values of the grid.
    candidates: the overall best grid points kept besides one per k_p value.
    lead_candidates: at most this many of those per-value candidates (with k_p fixed, one per G'
        value of the grid, of which there are g_points): the local minima along the axis first, by
        loss, then the other values by loss. The ranking's cost grows with the candidates: with k_p
        fixed, 33 of them made it take 3.5 s instead of 1.1 s on 60 rows
        (docs/devdocs/design-log.md).
    explore_rows: rows used to rank the candidates (a random subset of larger data sets).
    explore_steps: steps per candidate while ranking, for a ranking solver without ``few_steps``
        (``AbstractSolver.ranking_solver``; the gradient solvers rank with Levenberg-Marquardt);
        explore_steps_lm: the same for a solver with ``few_steps`` (Levenberg-Marquardt converges in
            5-10 steps).
    normal_steps: optimizer steps of the normal presolve (step 2) where it runs Levenberg-Marquardt
        (a method without ``normal_curves``, or E', E'' or tan_E fixed).
    runaway: a log-parameter that moved by more than e^runaway from its start went off along an
        undetermined
        direction: such a candidate is dropped, and a fit whose every candidate did is not
            converged.
    grid_method: the forward method of the grid's losses (step 3): ``viscoimpact_jax.ClosedForm()``
        by default, or None for the fit's own method. The grid only proposes candidates, which are
        then ranked by short local fits through the fit's own method, so the closed form's bias
        (docs/accuracy.md) does not reach the result; it computes the grid's losses about 100 times
        faster than ``Similarity`` and compiles in less time (docs/devdocs/design-log.md). A fit
        with a finite or fitted Coulomb friction screens through its own method: the closed form has
        no sliding.
    """

    g_decades: float = 2.0
    g_points: int = 33
    k_p_range: tuple = (0.5, 4.0)
    k_p_points: int = 10
    tan_G_grid: tuple = (0.02, 0.1, 0.3, 0.6, 0.9)
    candidates: int = 3
    lead_candidates: int = 10
    explore_rows: int = 200
    explore_steps: int = 150
    explore_steps_lm: int = 12
    normal_steps: int = 300
    runaway: float = 20.0
    grid_method: Any = vi.ClosedForm()

    def __post_init__(self):
        lo, hi = self.k_p_range
        checks = [
            (self.g_decades > 0, "g_decades > 0"),
            (self.g_points >= 1, "g_points >= 1"),
            (0 < lo < hi, "0 < k_p_range[0] < k_p_range[1]"),
            (self.k_p_points >= 2, "k_p_points >= 2"),
            (all(0 < t < 1 for t in self.tan_G_grid), "every tan_G in (0, 1)"),
            (self.candidates >= 1, "candidates >= 1"),
            (self.lead_candidates >= 1, "lead_candidates >= 1"),
            (self.explore_rows >= 1, "explore_rows >= 1"),
            (min(self.explore_steps, self.explore_steps_lm, self.normal_steps) >= 1, "steps >= 1"),
            (self.runaway > 0, "runaway > 0"),
            (
                self.grid_method is None or isinstance(self.grid_method, vi.AbstractMethod),
                "grid_method None or a forward method (ClosedForm(), Similarity(), Numerical())",
            ),
        ]
        bad = [text for ok, text in checks if not ok]
        if bad:
            raise ValueError(f"Globalization needs {', '.join(bad)}")

    @property
    def k_p_grid(self) -> np.ndarray:
        return np.geomspace(*self.k_p_range, self.k_p_points)

    def plausible(self, k_p):
        return (k_p >= self.k_p_range[0]) & (k_p <= self.k_p_range[1])

    def explore_steps_for(self, optimizer) -> int:
        return self.explore_steps_lm if optimizer.few_steps else self.explore_steps

    def screening_method(self, method, param):
        """The method of the grid's losses for a fit through ``method`` with parameterization
        ``param``: the fit's own where ``grid_method`` is None or the fit slides (a fitted or finite
        friction)."""
        sliding = (
            "log_friction" in param.free or param.fixed_dict.get("friction", math.inf) != math.inf
        )
        return for_values((method if self.grid_method is None or sliding else self.grid_method))


def _normal_presolve(z0s, impacts, base, observables, method, param, tol, optimizer, g):
    """Step 2: the starts with their normal slots fitted to the normal observables. k_p is held at
    the base value there (the normal data fix only k_p E'); each start's own k_p is restored at the
    same k_p E'."""
    free = list(param.free)
    normal_obs = tuple(o for o in observables if o in NORMAL_OBSERVABLES)
    normal_slots = [s for s in ("log_E", "logit_tan_E") if s in free]
    if not (normal_obs and normal_slots):
        return np.asarray(z0s)
    idx = [free.index(s) for s in normal_slots]
    zn = _normal_optimum(z0s[:, idx], impacts, base, normal_obs, method, param, normal_slots)
    if zn is None:
        # host arrays (np, not jnp.asarray): jnp.asarray of a host value compiles a program of its
        # own
        zn = solve_starts(
            np.asarray(z0s[:, idx]),
            base,
            pack_data(impacts, normal_obs),
            np.asarray(tol, z0s.dtype),
            None,
            observables=normal_obs,
            method=method,
            param=param.with_free(normal_slots),
            optimizer=optimizer.presolver(),
            max_steps=g.normal_steps,
            progress=None,
            quick_compile=True,
        )[0]
    out = np.array(z0s)
    out[:, idx] = np.asarray(zn)
    k_slot = param.k_p_slot
    if "log_E" in normal_slots and k_slot in free:
        out[:, free.index("log_E")] += param.log_k_p(float(base[k_slot]), np) - param.log_k_p(
            out[:, free.index(k_slot)], np
        )
    return out


def _grid_axes(free, g, param) -> list:
    """(slot, values, "offset" | "absolute") for each tangential slot that is free: values of the
    slot itself (for k_p, the slot values of ``Globalization.k_p_grid`` within the fit's bounds)."""
    axes = []
    for slot in free:
        if slot == "log_G":
            half = g.g_decades * math.log(10.0)
            axes.append((slot, np.linspace(-half, half, g.g_points), "offset"))
        elif slot == "logit_tan_G":
            t = np.asarray(g.tan_G_grid)
            axes.append((slot, np.log(t / (1 - t)), "absolute"))
        elif slot == param.k_p_slot:
            axes.append((slot, param.k_p_slot_value(_k_p_grid(g, param)), "absolute"))
    return axes


def _k_p_grid(g, param) -> np.ndarray:
    """``g.k_p_grid`` within the fit's k_p bounds: the bounds' own geometric grid where they are
    narrower."""
    grid = g.k_p_grid
    if param.k_p_bounds is None:
        return grid
    lo, hi = param.k_p_bounds
    inside = grid[(grid >= lo) & (grid <= hi)]
    return inside if inside.size >= 2 else np.geomspace(lo, hi, g.k_p_points)


def _grid_points(z0s, free, axes, param):
    """The grid around every start, (S, P, k), with k_p E' held where k_p moves; and the grid's
    points (P, a)."""
    mesh = np.meshgrid(*[a[1] for a in axes], indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)
    Z = np.repeat(np.asarray(z0s)[:, None, :], len(pts), axis=1)
    for j, (slot, _, kind) in enumerate(axes):
        i = free.index(slot)
        old = Z[:, :, i].copy()
        Z[:, :, i] = pts[None, :, j] + (old if kind == "offset" else 0.0)
        # keep k_p E' (set by the contact times) fixed
        if slot == param.k_p_slot and "log_E" in free:
            Z[:, :, free.index("log_E")] -= param.log_k_p(Z[:, :, i], np) - param.log_k_p(old, np)
    return Z, pts


# the normal optimum's logit tan_E stays within +-LOGIT_BOUND (tan_E within 1e-13 of a bound)
LOGIT_BOUND = 30.0


def _normal_optimum(zn0, impacts, base, observables, method, param, slots):
    """Step 2 on the host, without a compiled program, where the method's restitution and contact
    time follow its ``normal_curves`` (they depend on tan_E and k_p E' alone, Eqs. 25, 39, 41) and
    both normal slots are free with E'' and tan_E not fixed: the minimum of the normal observables'
    weighted squares itself, the same for every start. The restitution depends on tan_E alone, so
    its weighted mean fixes tan_E (bisection in logit tan_E); the contact times are then linear in
    (k_p E')^(-2/5), a one-parameter linear least squares. A start keeps its own value of a slot
    whose observable has no row. Returns (S, 2) slots or None (the caller's Levenberg-Marquardt
    presolve)."""
    curves = method.normal_curves
    if tuple(slots) != ("log_E", "logit_tan_E") or {"E_storage", "E_loss", "tan_E"} & set(
        param.fixed_dict
    ):
        return None
    d = host_data(impacts, observables)
    w = np.where(d["mask"], 1.0 / d["scale"] ** 2, 0.0)
    rows = {o: j for j, o in enumerate(observables)}
    out = np.array(zn0, dtype=float)

    def tan_E(logit):  # the slot's map, as in Parameterization.parameters
        return TAN_MAX["E"] / (1.0 + np.exp(-logit))

    if "restitution" in rows and w[rows["restitution"]].sum() > 0:
        j = rows["restitution"]
        e_mean = np.sum(w[j] * d["obs"][j]) / np.sum(w[j])
        lo, hi = -LOGIT_BOUND, LOGIT_BOUND  # the restitution falls with tan_E, so with its logit
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            e_mid = curves(tan_E(mid))[0]
            lo, hi = (mid, hi) if e_mid > e_mean else (lo, mid)
        out[:, 1] = 0.5 * (lo + hi)
    if "contact_time" in rows and w[rows["contact_time"]].sum() > 0:
        j = rows["contact_time"]
        k_p = float(
            param.fixed_values(base).get(
                "k_p", math.exp(param.log_k_p(float(base[param.k_p_slot]), np))
            )
        )
        tau = curves(tan_E(out[:, 1]))[1]  # (S,)
        c = d["factors"].time_scale[None] * tau[:, None]  # contact time = c K, K = (k_p E')^(-2/5)
        K = np.sum(w[j] * c * d["obs"][j], axis=1) / np.sum(w[j] * c * c, axis=1)
        ok = K > 0
        out[ok, 0] = -2.5 * np.log(K[ok]) - math.log(k_p)
    return out


def _lead_candidates(L, lead_values, cap):
    """Per start, the grid point of lowest loss L (S, P) for each value of the lead axis
    (``lead_values``, (P,)), (S, min(values, cap)) indices into the grid. Beyond ``cap`` values, the
    finite local minima along the axis (one per basin) come first, by loss, then the other values by
    loss."""
    # in the axis' order
    groups = [np.flatnonzero(lead_values == v) for v in np.unique(lead_values)]
    best = np.stack([grp[np.argmin(L[:, grp], axis=1)] for grp in groups], axis=1)
    if len(groups) <= cap:
        return best
    lb = np.take_along_axis(L, best, axis=1)
    edged = np.pad(lb, ((0, 0), (1, 1)), constant_values=np.inf)
    minimum = (lb <= edged[:, :-2]) & (lb <= edged[:, 2:]) & np.isfinite(lb)
    order = np.lexsort((lb, ~minimum), axis=1)[:, :cap]
    return np.take_along_axis(best, order, axis=1)


def candidates(
    z0s, impacts, base, data, observables, method, param, tol, optimizer, g: Globalization
):
    """Candidates (n_starts, c, k) for each start (module docstring, steps 1-3)."""
    free = list(param.free)
    raw = np.asarray(z0s)[:, None, :]
    z0s = _normal_presolve(z0s, impacts, base, observables, method, param, tol, optimizer, g)
    axes = _grid_axes(free, g, param)
    if not axes or all(o in NORMAL_OBSERVABLES for o in observables):
        return np.concatenate([raw, z0s[:, None, :]], axis=1)
    Z, pts = _grid_points(z0s, free, axes, param)
    L = np.asarray(
        _grid_losses(
            Z,
            base,
            data,
            observables=observables,
            method=g.screening_method(method, param),
            param=param,
        )
    )
    # the best point for each value of the first axis (k_p when free, else G'), so that
    # near-degenerate basins along it are all tried; then the overall best ones
    lead = next((j for j, a in enumerate(axes) if a[0] == param.k_p_slot), 0)
    per_value = _lead_candidates(L, pts[:, lead], g.lead_candidates)
    order = np.concatenate([per_value, np.argsort(L, axis=1)[:, : g.candidates]], axis=1)
    cand = Z[np.arange(Z.shape[0])[:, None], order]
    return np.concatenate([raw, z0s[:, None, :], cand], axis=1)


def rank_candidates(
    cands,
    pr,
    data_x,
    tol_arr,
    method,
    optimizer,
    steps,
    max_steps,
    g: Globalization,
    first_evaluation=None,
):
    """Short local fits of every candidate on the exploration rows; each start picks its best
    candidate with a plausible k_p (an implausible one only when none is left: the data often cannot
    tell k_p from G', P_x of Eq. 46, and such optima are a trade, not a measurement). Returns the
    candidates' z and loss, runaway flags, the pick per start, and per start (loss, k_p, picked
    loss) of the lowest, implausible, candidate where it beat the pick (NaN elsewhere). The fits
    stop after ``steps``; they run in the local fit's program (history of ``max_steps``), which the
    local fit reuses on the same rows. ``first_evaluation``: ``solve_starts``' first evaluation at
    the candidates, where the caller has it. Last: the evaluation at each start's pick (host loop;
    else None), for a local fit from there on the same rows."""
    n_s, n_c, k = cands.shape
    solution, last = solve_starts(
        np.asarray(cands.reshape(n_s * n_c, k)),
        pr.base,
        data_x,
        tol_arr,
        np.asarray(steps, np.int32),
        observables=pr.observables,
        method=method,
        param=pr.param,
        optimizer=optimizer,
        max_steps=max_steps,
        progress=None,
        first_evaluation=first_evaluation,
        with_evaluation=True,
    )
    z, loss = solution[:2]
    z, loss = (np.asarray(a).reshape((n_s, n_c) + np.shape(a)[1:]) for a in (z, loss))
    runaway = ran_off(z, cands, pr.param, g.runaway)
    # a fit that ran off is no candidate
    loss = np.where(runaway | ~np.isfinite(loss), np.inf, loss)
    kp = pr.param.k_p_on_host(z, pr.base)
    plausible = g.plausible(kp)
    any_plausible = np.any(plausible & np.isfinite(loss), axis=1, keepdims=True)
    pick = np.argmin(np.where(plausible | ~any_plausible, loss, np.inf), axis=1)
    sel, lowest = np.arange(n_s), np.argmin(loss, axis=1)
    better = loss[sel, lowest] < loss[sel, pick] * (1 - 1e-9)
    implausible = np.stack([loss[sel, lowest], kp[sel, lowest], loss[sel, pick]], axis=1)
    if last is not None:
        last = jax.tree_util.tree_map(lambda a: np.asarray(a)[sel * n_c + pick], last)
    return z, loss, runaway, pick, np.where(better[:, None], implausible, np.nan), last
