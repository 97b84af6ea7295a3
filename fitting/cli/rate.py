"""``viscoimpact fit --material-model ...``: rate-dependent fits and the model comparison, as text
and JSON."""

from __future__ import annotations

import math
import sys

import numpy as np

from viscoimpact_jax._io import atomic_write_json

from .. import compare_models, fit_rate_model, load_impacts
from .._problem.reach import unreachable_rows
from .._rate.bootstrap import rate_bootstrap
from .._rate.params import MODELS
from .._rate.plot import plot_rate_fit
from .._rate.sweep import frequency_sweep, plot_sweep, sweep_text
from .._report.text import intervals_text
from .common import (
    EXIT_INADEQUATE,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    UsageError,
    add_convention_argument,
    parse_assignments,
    parse_bounds,
    parse_max_deformation,
)
from .common import method_from_name as _method

MODEL_CHOICES = "constant, kelvin-voigt, zener, fractional-zener, prony:N or compare"


def _parse_model(text):
    """(model class, n_taus) for a --material-model name other than constant and compare."""
    base, _, n = text.partition(":")
    if base not in MODELS or base == "constant" or (n and base != "prony"):
        raise UsageError(f"--material-model must be one of {MODEL_CHOICES}; got {text!r}")
    if base == "prony" and not (n.isdigit() and int(n) >= 1):
        raise UsageError(f"--material-model prony:N needs N >= 1 relaxation times, got {text!r}")
    return MODELS[base], int(n) if n else None


def _value(v, s) -> str:
    if s is None or not math.isfinite(s):
        return f"{v:.6g} (not determined)"
    return f"{v:.6g} +- {s:.3g} ({100 * s / abs(v):.2g} %)" if v else f"{v:.6g} +- {s:.3g}"


def _fixed_text(v) -> str:
    return ", ".join(f"{x:.6g}" for x in v) if isinstance(v, tuple) else f"{v:.6g}"


def fit_text(res) -> str:
    """The report of one rate-model fit."""
    g = res.goodness
    lo, hi = res.omega_range
    lines = [
        f"material model: {res.model_name} ({type(res.method).__name__}); {res.status}",
        f"impact frequencies omega* = {lo:.4g}-{hi:.4g} rad/s",
    ]
    lines += [f"  {n:16s} {_value(v, res.std_errors.get(n))}" for n, v in res.parameters.items()]
    lines += [
        f"  {n:16s} {_fixed_text(v)} (fixed)"
        for n, v in res.fixed.items()
        if n != "k_h" or v != 1.0
    ]
    chi = (
        f"chi^2/dof = {g.chi2_per_dof:.3g} (p = {g.p_value:.2g})"
        if g.chi2 is not None
        else "no sigma columns"
    )
    lines.append(f"{chi}; AIC {res.aic:.5g}, BIC {res.bic:.5g}")
    lines += [f"note: {t}" for t in res.notes]
    verdict = {
        True: "the model describes the data",
        False: "the model does NOT describe the data",
        None: "cannot be judged (no sigma columns, no significant trend)",
    }[g.adequate]
    lines.append(f"verdict: {verdict}")
    lines += [f"  - {p}" for p in g.problems]
    return "\n".join(lines)


def comparison_text(c) -> str:
    """The comparison table and its recommendation."""
    head = (
        f"{'model':18s} {'k':>2s} {'chi2/dof':>9s} {'AIC':>10s} {'BIC':>10s} {'adequate':>9s}  "
        "omega* [rad/s]"
    )
    lines = [head]
    for name, f in c.fits.items():
        g = f.goodness
        chi = f"{g.chi2_per_dof:9.3g}" if g.chi2_per_dof is not None else f"{'-':>9s}"
        lo, hi = f.omega_range
        lines.append(
            f"{name:18s} {f.n_params:2d} {chi} {f.aic:10.5g} {f.bic:10.5g} {str(g.adequate):>9s}  "
            f"{lo:.4g}-{hi:.4g}{'' if f.converged else '  (not converged)'}"
        )
    lines.append("parameters:")
    for name, f in c.fits.items():
        values = ", ".join(
            f"{n} = {v:.4g}" for n, v in f.parameters.items() if not n.startswith("k_h")
        )
        lines.append(f"  {name:18s} {values}")
    if c.indistinguishable and len(c.indistinguishable) > 1:
        lines.append(f"indistinguishable (delta BIC < 2): {', '.join(c.indistinguishable)}")
    lines.append(f"recommended: {c.recommended or 'none'}: {c.reason}")
    return "\n".join(lines)


def cmd_fit_rate(args, impacts, method) -> int:
    """Fit one rate model, or compare them; write --json, --plot, --bootstrap; the exit code of
    ``viscoimpact fit``."""

    fix = parse_assignments(args.fix, "--fix")
    kw = dict(
        method=method,
        fix=fix,
        tie_poisson=args.tie_poisson,
        bounds=parse_bounds(args.bounds),
        max_deformation=parse_max_deformation(args.max_deformation),
        max_steps=args.max_steps or 200,
    )
    impacts = _reachable(impacts, method, args.drop_unreachable)
    print(
        f"fitting {impacts.n_rows} impacts from {args.csv} ({args.method}; material model "
        f"{args.material_model})",
        file=sys.stderr,
    )
    if args.material_model == "compare":
        c = compare_models(impacts, **kw)
        print(comparison_text(c))
        if args.json:
            atomic_write_json(args.json, c.to_json())
            print(f"wrote {args.json}")
        return EXIT_OK if c.recommended else EXIT_INADEQUATE
    model, n_taus = _parse_model(args.material_model)
    res = fit_rate_model(impacts, model, n_taus=n_taus, **kw)
    print(fit_text(res))
    data = res.to_json()
    if args.bootstrap:
        b = rate_bootstrap(res, n=args.bootstrap)
        print(intervals_text(b))
        data["intervals"] = b.to_json()
    if args.json:
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    if args.plot:
        plot_rate_fit(res, impacts, args.plot)
        print(f"wrote {args.plot}")
    if res.invalid_rows:
        return EXIT_INADEQUATE
    if not res.converged:
        return EXIT_NOT_CONVERGED
    return EXIT_INADEQUATE if res.adequate is False else EXIT_OK


def _reachable(impacts, method, drop):
    """The impacts, less the rows no parameter can produce (``fitting._problem.reach``) where
    ``drop``; those rows named on stderr either way (they make the fit inadequate when kept)."""
    bad = unreachable_rows(impacts, method)
    for r in bad:
        print(f"viscoimpact: warning: {r.where}: unreachable: {r.message}", file=sys.stderr)
    if not (drop and bad):
        return impacts
    keep = np.setdiff1d(np.arange(impacts.n_rows), [r.index for r in bad])
    if keep.size == 0:
        raise UsageError("every row is unreachable by the model; nothing to fit")
    return impacts.subset(keep)


SWEEP_MODELS = ("kelvin-voigt", "zener", "fractional-zener")


def cmd_sweep(args) -> int:
    """``viscoimpact sweep``: the moduli per group at the frequencies the group probes; --plot
    overlays the rate models fitted to all rows."""

    impacts = load_impacts(args.csv, args.convention)
    method = _method(args.method)
    fix = parse_assignments(args.fix, "--fix")
    limits = dict(
        bounds=parse_bounds(args.bounds),
        max_deformation=parse_max_deformation(args.max_deformation),
    )
    try:
        sweep = frequency_sweep(
            impacts, bins=args.bins, method=method, fix=fix, tie_poisson=args.tie_poisson, **limits
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    print(sweep_text(sweep))
    if args.json:
        atomic_write_json(args.json, sweep.to_json())
        print(f"wrote {args.json}")
    if args.plot:
        c = compare_models(
            impacts,
            SWEEP_MODELS,
            method=method,
            fix={**fix, "k_p": sweep.k_p},
            tie_poisson=args.tie_poisson,
            **limits,
        )
        models = {k: f.model for k, f in c.fits.items() if f.converged}
        plot_sweep(sweep, args.plot, models)
        print(f"wrote {args.plot} (curves: {', '.join(models) or 'none converged'})")
    return EXIT_OK


def register(sub) -> None:
    p = sub.add_parser(
        "sweep", help="moduli per group of impacts at the frequencies each probes (like a DMA)"
    )
    p.add_argument("csv", help="impacts CSV; an optional group column groups the rows")
    add_convention_argument(p)
    p.add_argument(
        "--bins",
        type=int,
        default=5,
        help="without a group column: bins of v_normal with equal row counts (default 5)",
    )
    p.add_argument(
        "--method", default="similarity", help="similarity (default), numerical or closed-form"
    )
    p.add_argument(
        "--fix",
        action="append",
        metavar="NAME=VALUE",
        help="hold a parameter in every group (k_p: else estimated once from all rows)",
    )
    p.add_argument(
        "--tie-poisson", type=float, metavar="NU", help="tie G' = E' / (2 (1 + NU)) in every group"
    )
    p.add_argument(
        "--bounds",
        action="append",
        metavar="k_p=LOW:HIGH",
        help="the range of k_p estimated from all rows (default k_p=0.5:4; k_p=none: unbounded)",
    )
    p.add_argument(
        "--max-deformation",
        metavar="X",
        default=None,
        help="the largest max_compression / radius of a valid row (default 0.1); none: no limit",
    )
    p.add_argument("--json", metavar="FILE", help="write the sweep as JSON")
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="E', E'', tan_E against omega*, with the fitted "
        "kelvin-voigt, zener and fractional-zener curves",
    )
    p.set_defaults(func=cmd_sweep)
