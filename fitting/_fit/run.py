"""The run: starts, globalization and local fits over the devices, and the refits that hold
undetermined directions."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np

from viscoimpact_jax import _distributed

from .._compile import chunks
from .._compile.optimum import _parameters_jit
from .._compile.programs import _local_fit, evaluate_starts, ran_off, solve_starts
from .._problem import hold as _hold
from .._problem.loss import pack_data
from .._problem.priors import prior_arrays
from .._problem.transforms import PARAMETERS
from .._solver.base import RESULTS
from .globalization import candidates, rank_candidates
from .problem import _every_slot_moves
from .report import _cell_weights, _optimum
from .status import _left_out


def _hold_undetermined(problem, run, method, optimizer, g, kw) -> tuple:
    """Hold what the data and priors do not determine (``fitting._problem.hold``), one parameter at
    a time: move the optimum along the loose direction to the held value, hold the slot there and
    fit on, with the same compiled programs. Returns the problem (its base holding the held slots),
    the run, and parameter -> (value, where the value comes from, the direction's 1-sigma spread in
    log before it was held). Nothing is held at an end point where rows are invalid, and a hold that
    leaves rows invalid is undone."""
    held, slots = {}, {}
    for _ in range(_hold.MAX_HOLDS):
        at, best, loss = _optimum(problem, run, method)
        if not np.isfinite(loss[best]) or np.any(np.rint(at["status"]) != 0):
            break
        values = dict(zip(PARAMETERS, np.asarray(at["parameters"], float)))
        free = problem.param.free
        left_out = _left_out(problem, values)
        weights = _cell_weights(problem, at, len(free) - len(left_out))
        I = _hold.information(at, weights, prior_arrays(problem.priors)["weight"])
        v, move, spread = _hold.loose_direction(I, at["dlogp_dz"], left_out)
        name, slot = (None, None) if v is None else _hold.parameter_to_hold(move, free, slots)
        if name is None:
            break
        start = dict(
            zip(
                PARAMETERS,
                np.asarray(
                    jax.device_get(_parameters_at(run["first_candidates"][best], problem)), float
                ),
            )
        )
        value, source = _hold.hold_value(name, problem.priors, start, problem.param.k_p_bounds)
        moved = problem.param.all_slots_from_parameters(
            _hold.held_tangent(_hold.along(values, move, name, value), name, start)
        )
        z = np.array([slots.get(s, moved[s]) for s in free])
        trial = problem.holding({**slots, slot: moved[slot]})
        refit = _refit(trial, run, method, optimizer, g, kw, z)
        if not _all_valid(trial, refit, method):
            break
        slots[slot] = moved[slot]
        problem, run, held[name] = (
            trial,
            refit,
            {
                "source": source,
                "spread_1sigma": spread,
                "slot": slot,
                "z": float(slots[slot]),
                "given": _hold.conditional_on(move, name, spread),
            },
        )
    return problem, run, held


def _all_valid(problem, run, method) -> bool:
    at, best, loss = _optimum(problem, run, method)
    return bool(np.isfinite(loss[best]) and not np.any(np.rint(at["status"]) != 0))


def _parameters_at(z, problem):
    p = _parameters_jit(np.asarray(z), problem.base, param=problem.param)
    return [p[n] for n in PARAMETERS]


def _refit(problem, run, method, optimizer, g, kw, z) -> dict:
    """The local fit again from z (k,), for ``problem``'s holds, at the shapes of ``run``
    (``_run``'s output: as many starts, padded alike), so that it runs the programs compiled for the
    first."""
    tol = np.asarray(kw["tol"], problem.z0.dtype)
    local = functools.partial(
        _local_fit,
        base=problem.base,
        data=problem.data,
        tol=tol,
        observables=problem.observables,
        method=method,
        param=problem.param,
        optimizer=optimizer,
        max_steps=kw["max_steps"],
        runaway=g.runaway,
        progress=kw["progress"],
        pad_to=run.get("pad_to"),
    )
    Z0 = np.broadcast_to(np.asarray(z, problem.z0.dtype), np.shape(run["z"])).copy()
    out = _starts_over_devices(local, Z0, np.zeros(Z0.shape[0], bool))
    out.update(
        implausible=run["implausible"],
        first_candidates=run["first_candidates"],
        pad_to=run.get("pad_to"),
    )
    return out


def _build_and_run(build, method, optimizer, g, kw) -> tuple:
    """The problem (``build(check_dependence=...)``) and ``_run``'s output. Where the globalization
    ranks its candidates through the host loop, that loop's first evaluation (the Jacobian at every
    start) shows which slots the data depend on, and the structural check compiles no program of its
    own; only where a slot moves no residual there is the problem built again with the check, and
    fitted again."""
    in_ranking = kw["globalize"] and optimizer.ranking_solver().host_loop
    problem = build(check_dependence=not in_ranking)
    run = _run(problem, method, optimizer, g, **kw)
    if run is None:
        problem = build()
        run = _run(problem, method, optimizer, g, **kw)
    return problem, run


def _starts(z0, free, n_starts, seed) -> np.ndarray:
    """The start z0 and n_starts - 1 random ones around it: log-slots over +-1 decade, logits over
    +-2."""
    if n_starts <= 1:
        return z0[None]
    spread = np.where([s.startswith("log_") for s in free], math.log(10.0), 2.0)
    offsets = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_starts - 1, z0.size)) * spread
    return np.concatenate([z0[None], z0[None] + offsets], axis=0).astype(z0.dtype)


def _run(
    problem, method, optimizer, g, *, max_steps, tol, n_starts, seed, progress, globalize
) -> dict | None:
    """Globalize (optionally), rank the candidates and fit locally: the host copy of
    ``_local_fit``'s output, plus "implausible" (a lower-loss candidate with an implausible k_p was
    passed over: its loss and k_p). None where the problem's structural check was left to the
    ranking and a slot moves no residual there."""
    pr = problem
    z0s = _starts(pr.z0, pr.param.free, n_starts, seed)
    data_x, impacts_x = pr.data, pr.impacts
    if globalize and pr.impacts.n_rows > g.explore_rows:
        rows = np.random.default_rng(seed).choice(pr.impacts.n_rows, g.explore_rows, replace=False)
        impacts_x = pr.impacts.subset(np.sort(rows))
        data_x = pack_data(impacts_x, pr.observables)
    tol_arr = np.asarray(tol, pr.z0.dtype)
    cands = (
        candidates(
            z0s, impacts_x, pr.base, data_x, pr.observables, method, pr.param, tol, optimizer, g
        )
        if globalize
        else z0s[:, None, :]
    )
    local = functools.partial(
        _local_fit,
        base=pr.base,
        data=pr.data,
        tol=tol_arr,
        observables=pr.observables,
        method=method,
        param=pr.param,
        optimizer=optimizer,
        max_steps=max_steps,
        runaway=g.runaway,
        progress=progress,
    )
    n_s = cands.shape[0]
    first_chunk = functools.partial(
        _on_a_chunk_first, pr, method=method, optimizer=optimizer, tol=tol_arr, seed=seed,
        max_steps=max_steps, runaway=g.runaway,
    )  # fmt: skip
    if cands.shape[1] == 1:  # one candidate per start: one device call fits, polishes and reports
        out = _starts_over_devices(local, first_chunk(cands[:, 0]), np.zeros(n_s, dtype=bool))
        implausible = None
    else:  # rank each start's candidates on the exploration rows, then refine its pick on all rows
        ranker = optimizer.ranking_solver()
        steps = min(max_steps, g.explore_steps_for(ranker))
        first = None
        if not pr.dependence_checked:
            first = evaluate_starts(
                cands.reshape(-1, cands.shape[-1]),
                pr.base,
                data_x,
                observables=pr.observables,
                method=method,
                param=pr.param,
            )
            if not _every_slot_moves(first):
                return None
        z, loss, runaway, pick, implausible, last = rank_candidates(
            cands, pr, data_x, tol_arr, method, ranker, steps, max_steps, g, first
        )
        sel = np.arange(n_s)
        pad_to = None
        # the ranking's compiled solve, and its evaluation at the picks, on the same rows
        if data_x is pr.data and ranker == optimizer:
            pad_to = cands.shape[0] * cands.shape[1]
            local = functools.partial(local, pad_to=pad_to, first_evaluation=last)
        picks = first_chunk(np.asarray(z[sel, pick])) if pad_to is None else z[sel, pick]
        out = _starts_over_devices(local, np.asarray(picks), np.asarray(runaway[sel, pick]))
        out["pad_to"] = pad_to
    out.update(implausible=implausible, first_candidates=cands[:, 0])
    return out


def _on_a_chunk_first(pr, Z, *, method, optimizer, tol, seed, max_steps, runaway):
    """The starts Z (S, k) moved to their optimum on one chunk of rows drawn at random
    (``fitting._compile.chunks``: the same compiled evaluation as the whole data's chunks), where
    the data hold at least two chunks and the host runs the Levenberg-Marquardt loop: the fit on all
    rows then starts within the chunk's noise of its optimum, and takes fewer of its steps, each of
    which evaluates every row. A start that does not converge there, or runs off, stays where it
    was."""
    n = pr.impacts.n_rows
    size = chunks.chunk_size(n)
    if not (optimizer.host_loop and isinstance(Z, np.ndarray)) or n < 2 * size:
        return Z
    rows = np.sort(np.random.default_rng(seed).choice(n, size, replace=False))
    data = pack_data(pr.impacts.subset(rows), pr.observables)
    static = dict(observables=pr.observables, method=method, param=pr.param)
    sol = solve_starts(
        Z, pr.base, data, tol, np.asarray(max_steps, np.int32), optimizer=optimizer,
        max_steps=max_steps, progress=None, **static,
    )  # fmt: skip
    z = np.asarray(sol.z)
    ok = np.isfinite(sol.loss) & RESULTS.converged(np.asarray(sol.result))
    ok &= ~ran_off(z, Z, pr.param, runaway)
    return np.where(ok[:, None], z, Z).astype(Z.dtype)


def _starts_over_devices(local, Z0, flagged) -> dict:
    """``local(Z0, flagged)`` on the host: the starts split over the devices of every process when
    their number is a multiple of the device count (several processes: each runs its share, the
    results are gathered), else all on the default device."""
    mesh = _distributed.global_mesh()
    if mesh.devices.size == 1 or Z0.shape[0] % mesh.devices.size:
        return jax.device_get(local(Z0, flagged))
    rows = _distributed.sharded(mesh)
    return _distributed.fetch_full(
        local(_distributed.put_full(Z0, rows), _distributed.put_full(flagged, rows))
    )
