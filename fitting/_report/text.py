"""Plain-text and plotted reports of a ``FitResult``."""

from __future__ import annotations

import math

import numpy as np

from viscoimpact_jax._io import atomic_savefig

from .._problem.transforms import PARAMETERS
from .._uncertainty.identifiability import _PRETTY
from . import advice as _advice
from .goodness import COVARIATES, covariates

UNITS = {
    "E_storage": "Pa",
    "E_loss": "Pa",
    "G_storage": "Pa",
    "G_loss": "Pa",
    "k_p": "-",
    "friction": "-",
}


def table(result) -> str:
    """One line per parameter: value, standard error, unit, and whether the data determine it (with
    the source of a parameter that has a prior), or why it is fixed, held or at a bound."""
    lines = [
        f"{'parameter':<10} {'value':>12} {'std.error':>12} {'rel.error':>9}  {'unit':<4} "
        "determined"
    ]
    for n in PARAMETERS:
        if n not in result.parameters:  # friction of a no-slip fit (inf, the paper's model)
            continue
        v, se = result.parameters[n], result.std_errors[n]
        tag = _tag(result, n)
        shown = (
            math.isfinite(se)
            and n not in result.fixed
            and n not in result.held
            and n not in result.at_bound
        )
        se_s = f"{se:.4g}" if shown else "-"
        rel = f"{se / abs(v) * 100:.2f}%" if shown and v != 0 else "-"
        lines.append(f"{n:<10} {v:>12.6g} {se_s:>12} {rel:>9}  {UNITS[n]:<4} {tag}")
    return "\n".join(lines)


def _tag(result, n) -> str:
    """The table's last column for parameter n."""
    if n in result.fixed:
        return "fixed"
    if n in result.held:
        return f"held: {result.held[n]['source']}"
    if n in result.at_bound:
        return f"at {result.at_bound[n]}: not a result"
    if not result.determined.get(n, False):
        return "NO (undetermined)"
    tag = "weakly" if n in result.weak_directions.parameters else "yes"
    given = [h for h, info in result.held.items() if n in info.get("given", ())]
    tag = f"{tag}, given {' and '.join(given)}" if given else tag
    source = result.sources.get(n, "data")
    return (
        tag
        if source == "data"
        else f"{tag} (from the {source})"
        if source == "prior"
        else f"{tag} ({source})"
    )


def intervals_text(b) -> str:
    """The block of bootstrap (or posterior) intervals."""
    lines = [
        f"intervals ({b.method}, n = {b.n}, converged {100 * b.converged_fraction:.1f} %):",
        f"{'parameter':<10} {'p16':>12} {'p84':>12} {'p2.5':>12} {'p97.5':>12} {'std':>11}",
    ]
    for n, q in b.intervals.items():
        if not b.std_errors[n] > 1e-12 * abs(q["p50"]):
            continue  # fixed or tied: no spread beyond rounding
        lines.append(
            f"{n:<10} {q['p16']:>12.6g} {q['p84']:>12.6g} {q['p2.5']:>12.6g} {q['p97.5']:>12.6g} "
            f"{b.std_errors[n]:>11.4g}"
        )
    return "\n".join(lines)


MAX_LISTED_ROWS = 10  # rows named in the report; the JSON has them all


def _rows_text(title, issues) -> list:
    if not issues:
        return []
    lines = [f"{title}: {len(issues)}"]
    lines += [f"  {r.where}: {r.status}: {r.message}" for r in issues[:MAX_LISTED_ROWS]]
    if len(issues) > MAX_LISTED_ROWS:
        lines.append(f"  ... and {len(issues) - MAX_LISTED_ROWS} more (see the JSON)")
    return lines


def _goodness_lines(g) -> list:
    lines = []
    if g.chi2 is not None:
        lines.append(
            f"chi^2 = {g.chi2:.4g}, dof = {g.dof}, chi^2/dof = {g.chi2_per_dof:.3g}, p = "
            f"{g.p_value:.3g}"
        )
    worst = g.worst_trend
    if worst is not None:
        lines.append(f"strongest residual trend: {worst.text}")
    return lines


def verdict(result) -> str:
    """The verdict: does the model describe the data? Never "describes" for a fit that did not
    converge."""
    g = result.goodness
    if not result.converged and result.result.name != "INVALID_ROWS":
        lines = ["verdict: not judged: the fit did not converge (see the status above)"]
        if g.adequate is False:
            lines += ["  at the end point the model does not describe the data:"] + [
                f"  - {p}" for p in g.problems
            ]
            lines += [f"  what might help: {t}" for t in result.suggestions]
        return "\n".join(lines)
    if g.adequate is None:
        return (
            "verdict: cannot be judged (no sigma columns: give *_sigma columns for a chi^2 test); "
            "no material "
            "residual trend found"
        )
    if g.adequate:
        return (
            "verdict: the model describes the data (chi^2 within p >= 1e-3; no residual trend both "
            "significant and material)"
        )
    lines = ["verdict: the model does NOT describe the data:"] + [f"  - {p}" for p in g.problems]
    lines += [f"  what might help: {t}" for t in result.suggestions]
    return "\n".join(lines)


def _held_lines(result) -> list:
    """Each held parameter: its value, where it comes from, and what would determine it instead."""
    lines = []
    ctx = result.context
    for n, h in result.held.items():
        spread = h["spread_1sigma"]
        how = (
            "the data do not determine it at all"
            if not math.isfinite(spread)
            else "the data leave a direction through it loose by a factor "
            f"{math.exp(min(spread, 700)):.3g} "
            "at 1 sigma"
        )
        unit = "" if UNITS[n] == "-" else f" {UNITS[n]}"
        lines.append(
            f"held: {n} = {result.parameters[n]:.6g}{unit} ({h['source']}): {how}; it is not a "
            "result. "
            f"To determine it, {_advice.add_or_fix(ctx, (n,))}"
        )
    return lines


def _combination_lines(result) -> list:
    """Where the data leave a direction undetermined: the combinations they do determine (to a
    relative standard error of at most 50 %, ``FitResult.determined_values``), and what would
    determine the rest."""
    if not result.identifiability.undetermined_combinations:
        return []
    parts = [
        f"{d['combination']} = {d['value']:.6g} +- {100 * d['std_error'] / abs(d['value']):.3g} %"
        for d in result.determined_values()
        if d["value"]
    ]
    names = [n for n in result.identifiability.names if not result.determined.get(n, False)]
    lines = [
        "determined combinations: " + ("; ".join(parts) if parts else "none to better than 50 %")
    ]
    return lines + [f"to determine the rest, {_advice.add_or_fix(result.context, names)}"]


def _weak_lines(result) -> list:
    """Where the data pin determined parameters down only loosely: which, along what, and the pairs
    they do pin down (``FitResult.weak_directions``)."""
    weak = result.weak_directions
    if not weak.parameters:
        return []
    rel = [100 * result.std_errors[n] / abs(result.parameters[n]) for n in weak.parameters]
    along = "; ".join(f"along {t} a factor {f:.3g} at 1 sigma" for t, f in weak.directions)
    lines = [
        f"warning: weakly determined: {', '.join(_PRETTY[n] for n in weak.parameters)} (standard "
        "errors "
        f"{min(rel):.3g}-{max(rel):.3g} %){': ' + along if along else ''}; along so long a valley "
        "the "
        "loss is rarely quadratic, so their error bars are only a guide. To separate them, "
        f"{_advice.add_or_fix(result.context, weak.parameters)}."
    ]
    parts = [
        f"{d['combination']} = {d['value']:.6g} +- {100 * d['std_error'] / abs(d['value']):.3g} %"
        for d in result.weak_values()
        if d["std_error"] <= 0.5 * abs(d["value"])
    ]
    return lines + (["well determined among them: " + "; ".join(parts)] if parts else [])


def quality(result) -> str:
    lines = [
        f"fit: {result.status}",
        f"rows: {result.n_rows}; loss (mean 0.5 r^2): {result.loss:.6g}",
        result.constraints.text(),
    ]
    for o, f in result.goodness.per_observable.items():
        chi = "" if f.chi2 is None else f"  chi^2/dof = {f.chi2 / f.dof:.3g} (p = {f.p_value:.3g})"
        lines.append(f"  {o:<18} n = {f.n:<4d} RMS weighted residual = {f.rms:.4g}{chi}")
    lines += _goodness_lines(result.goodness)
    title = "unreachable rows (dropped)" if result.dropped_unreachable else "unreachable rows"
    lines += _rows_text(title, result.unreachable_rows)
    lines += _rows_text("rows outside the domain at the optimum", result.invalid_rows)
    lines += _slip_lines(result)
    ident = result.identifiability
    cond = "inf" if not math.isfinite(ident.condition_number) else f"{ident.condition_number:.3g}"
    lines.append(f"identifiability: condition number of J^T J (log-parameters) = {cond}")
    lines += [f"warning: {w}" for w in ident.warnings]
    lines += _held_lines(result)
    lines += _combination_lines(result)
    lines += _weak_lines(result)
    lines.append(verdict(result))
    return "\n".join(lines)


def _figure(n_rows, n_cols, size):
    """A figure that is not registered with pyplot: the caller's matplotlib backend is left
    alone."""
    # matplotlib when a figure is drawn: its import would cost every run
    from matplotlib.figure import Figure

    return Figure(figsize=(size[0] * n_cols, size[1] * n_rows))


def plot(result, impacts, path) -> None:
    """Measured against predicted (top row), and the weighted residuals against v_normal, the
    incidence angle and the radius (one row each), one column per observable: trends of the
    residuals show model error that measured-against-predicted hides."""

    obs = list(result.predictions)
    fig = _figure(1 + len(COVARIATES), len(obs), (4, 3))
    axes = fig.subplots(1 + len(COVARIATES), len(obs), squeeze=False)
    covs = covariates(impacts)
    units = {
        "v_normal": "v_normal [m/s]",
        "incidence_angle": "incidence angle [deg]",
        "radius": "radius [m]",
    }
    for j, o in enumerate(obs):
        ax = axes[0, j]
        y, p = impacts.observed[o], result.predictions[o]
        m = ~np.isnan(y)
        sig = impacts.sigma.get(o)
        ax.errorbar(p[m], y[m], yerr=None if sig is None else sig[m], fmt="o", ms=3, alpha=0.8)
        lo, hi = min(p[m].min(), y[m].min()), max(p[m].max(), y[m].max())
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlabel(f"predicted {o}")
        ax.set_ylabel(f"measured {o}")
        r = result.residuals[o]
        for i, c in enumerate(COVARIATES, start=1):
            ax = axes[i, j]
            ax.plot(covs[c], -r, "o", ms=3, alpha=0.8)  # measured - predicted
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlabel(units[c])
            unit = " [sigma]" if impacts.sigma.get(o) is not None else " [rel.]"
            ax.set_ylabel(f"{o}: measured - predicted{unit}")
    fig.suptitle(
        "viscoimpact fit: measured against predicted; residuals against the impact conditions"
    )
    fig.tight_layout()
    atomic_savefig(fig, path)


def _slip_lines(result) -> list:
    """The Coulomb check at the optimum (FitResult.slip_check)."""
    check = result.slip_check
    if check is None:
        return []
    mu = math.inf if result.material.friction is None else float(result.material.friction)
    need = check["friction_required"]
    need_text = "n/a" if need is None else f"{need:.4g}"
    if math.isinf(mu):
        tip = _advice.friction_required_tip(result.context, need)
        return [
            f"sliding: no-slip fit (friction = inf); it holds for friction >= {need_text} (the "
            "largest "
            "friction_required of the rows)"
            + (f"; {tip}" if tip and result.goodness.adequate else "")
        ]
    return [
        f"sliding: {check['sliding_rows']} of {result.scenes.radius.size} rows slid at the optimum "
        f"(friction = {mu:.4g}; the no-slip solution needs friction >= {need_text})"
    ]
