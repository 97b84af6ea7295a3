"""``viscoimpact fit``: the main job."""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from viscoimpact_jax._io import atomic_write_json

from .. import LBFGS, LevenbergMarquardt, Optimistix, bootstrap, fit, load_impacts
from .._fit import CLOSED_FORM_WARNING, ClosedFormBiasWarning
from .._problem.transforms import Parameterization
from .._report import text as _report
from .._report.result import FitStatus
from .._sampling.posterior import PosteriorWarning, corner_plot, sample_posterior
from .._solver.optimistix_solver import _optimistix
from .common import (
    EXIT_INADEQUATE,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    UsageError,
    add_convention_argument,
    parse_assignments,
    parse_bounds,
    parse_max_deformation,
    parse_priors,
)
from .common import method_from_name as _method
from .fit_options import (
    FIT_EPILOG,
    _constraint_options,
    _model_options,
    _output_options,
    _solver_options,
    _uncertainty_options,
)
from .rate import cmd_fit_rate


def _parse_fix(items) -> dict:
    return parse_assignments(items, "--fix")


def cmd_fit(args) -> int:

    check_options(args)
    limits = constraint_options(args)  # bad values are refused before the file is read
    fix = _parse_fix(args.fix)
    method = _method(args.method)
    if args.material_model == "constant":  # a rate model's parameterization checks its own fix
        Parameterization.build(fix, args.tie_poisson, args.fit_friction)  # FitInputError: exit 2
    impacts = load_impacts(args.csv, args.convention)
    if args.bootstrap:
        check_bootstrap_rows(impacts, args)
    if args.material_model != "constant":
        return cmd_fit_rate(args, impacts, method)
    if method.approximate:
        print(f"viscoimpact: warning: {CLOSED_FORM_WARNING}", file=sys.stderr)
    optimizers = {"lbfgs": LBFGS(), "lm": LevenbergMarquardt(), "optimistix": Optimistix()}
    if args.optimizer == "optimistix":
        try:
            _optimistix()
        except ImportError as e:
            raise UsageError(f"--optimizer optimistix: {e}") from None

    def progress(step, loss):
        print(f"  step {int(step):5d}  loss {float(loss):.6g}", file=sys.stderr, flush=True)

    print(
        f"fitting {impacts.n_rows} impacts from {args.csv} ({args.method}; observed: "
        f"{', '.join(impacts.observables)})",
        file=sys.stderr,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ClosedFormBiasWarning)  # printed above as one line
        result = fit(
            impacts,
            method=method,
            fix=fix,
            tie_poisson=args.tie_poisson,
            fit_friction=args.fit_friction,
            n_starts=args.starts or 1,
            max_steps=args.max_steps or 500,
            optimizer=optimizers[args.optimizer or "lm"],
            progress=progress if not args.quiet else None,
            drop_unreachable=args.drop_unreachable,
            **limits,
        )
    print(_report.table(result))
    print(_report.quality(result))
    data = result.to_json()
    if args.bootstrap:
        b = bootstrap(
            impacts,
            n=args.bootstrap,
            kind=args.bootstrap_kind or "cases",
            result=result,
            fix=_parse_fix(args.fix),
            tie_poisson=args.tie_poisson,
        )
        print(_report.intervals_text(b))
        data["intervals"] = b.to_json()
    if args.posterior:
        data["posterior"] = _posterior(args, impacts, result)
    if args.json:
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    if args.plot:
        _report.plot(result, impacts, args.plot)
        print(f"wrote {args.plot}")
    return fit_exit_code(result)


# option -> the modes it applies to ("constant": constant moduli, "rate": one rate-dependent model,
# "compare": the comparison of the models), and the default that means "not given"
MODES = ("constant", "rate", "compare")
OPTION_MODES = {
    "fit_friction": (("constant",), False),
    "starts": (("constant",), None),
    "optimizer": (("constant",), None),
    "posterior": (("constant",), False),
    "prior": (("constant",), None),
    "no_hold": (("constant",), False),
    "samples": (("constant",), None),
    "warmup": (("constant",), None),
    "chains": (("constant",), None),
    "plot": (("constant", "rate"), None),
    "bootstrap": (("constant", "rate"), 0),
    "bootstrap_kind": (("constant", "rate"), None),
}
WHY_NOT = {
    "rate": "a rate-dependent fit (its own Levenberg-Marquardt starts over omega tau, no slip, no "
    "priors)",
    "compare": "--material-model compare (run one model, --material-model NAME, for that)",
}


def _mode(args) -> str:
    return {"constant": "constant", "compare": "compare"}.get(args.material_model, "rate")


def check_options(args) -> None:
    """Every option given must apply to the mode (``OPTION_MODES``) and to the options beside it:
    else a UsageError (exit 2) with a one-line reason, before anything is read or fitted."""
    mode = _mode(args)
    for name, (modes, default) in OPTION_MODES.items():
        value = getattr(args, name)
        if value != default and mode not in modes:
            raise UsageError(f"--{name.replace('_', '-')} does not apply to {WHY_NOT[mode]}")
    needs = {
        "bootstrap_kind": ("bootstrap", 0),
        "samples": ("posterior", False),
        "warmup": ("posterior", False),
        "chains": ("posterior", False),
    }
    for name, (other, off) in needs.items():
        if getattr(args, name) is not None and getattr(args, other) == off:
            raise UsageError(f"--{name.replace('_', '-')} applies to --{other} only")
    for name in ("bootstrap", "posterior"):
        if getattr(args, name) and args.fit_friction:
            raise UsageError(
                f"--{name} of a fit with --fit-friction is not implemented; fix the friction "
                "(--fix friction=MU) to resample the other parameters"
            )
    if args.bootstrap and args.bootstrap_kind == "residuals" and mode == "rate":
        raise UsageError(
            "--bootstrap-kind residuals does not apply to a rate-dependent fit: use cases"
        )
    if args.optimizer is not None and args.optimizer not in ("lm", "lbfgs", "optimistix"):
        raise UsageError(f"--optimizer must be lm, lbfgs or optimistix, got {args.optimizer!r}")
    for name, low in (
        ("starts", 1),
        ("max_steps", 1),
        ("samples", 2),
        ("warmup", 0),
        ("chains", 1),
    ):
        value = getattr(args, name)
        if value is not None and value < low:
            raise UsageError(f"--{name.replace('_', '-')} must be >= {low}, got {value}")
    if args.bootstrap and args.bootstrap < 2:
        raise UsageError(f"--bootstrap N needs N >= 2, got {args.bootstrap}")


BOOTSTRAP_MIN_ROWS = 10  # resampling fewer rows tells nothing about the error bars


def check_bootstrap_rows(impacts, args) -> None:
    """--bootstrap needs at least BOOTSTRAP_MIN_ROWS rows and at least the free parameters plus 3
    (UsageError)."""
    try:
        k = len(
            Parameterization.build(_parse_fix(args.fix), args.tie_poisson, args.fit_friction).free
        )
    except ValueError:
        k = 5  # the fit itself reports the bad --fix
    need = max(BOOTSTRAP_MIN_ROWS, k + 3)
    if impacts.n_rows < need:
        raise UsageError(
            f"--bootstrap needs at least {need} rows (10, and the {k} free parameters plus 3): "
            f"{args.csv} has {impacts.n_rows}; resampling so few rows gives intervals that mean "
            "nothing (a single row resamples to itself)"
        )


def constraint_options(args) -> dict:
    """fit's bounds, max_deformation, priors and hold from the command line."""
    return dict(
        bounds=parse_bounds(args.bounds),
        max_deformation=parse_max_deformation(args.max_deformation),
        priors=parse_priors(args.prior),
        hold=not args.no_hold,
    )


def fit_exit_code(result) -> int:
    """The exit code of a fit: 4 where rows are invalid at the end point (never a plain
    convergence), 3 where it did not converge, 4 where it converged but the model does not describe
    the data, else 0."""
    if result.result is FitStatus.INVALID_ROWS:
        return EXIT_INADEQUATE
    if not result.converged:
        return EXIT_NOT_CONVERGED
    return EXIT_INADEQUATE if result.adequate is False else EXIT_OK


def _posterior(args, impacts, result) -> dict:
    """--posterior: NUTS samples (numpyro), the intervals block, a corner plot next to --plot; its
    JSON."""
    try:
        with warnings.catch_warnings():  # printed below, with the diagnostics
            warnings.simplefilter("ignore", PosteriorWarning)
            post = sample_posterior(
                impacts,
                num_samples=args.samples or 1000,
                num_warmup=500 if args.warmup is None else args.warmup,
                chains=args.chains or 2,
                result=result,
                fix=_parse_fix(args.fix),
                tie_poisson=args.tie_poisson,
            )
    except ImportError as e:
        raise UsageError(str(e)) from None
    except ValueError as e:
        raise UsageError(f"--posterior: {e}") from None
    print(_report.intervals_text(post))
    d = post.diagnostics
    print(
        f"NUTS: {d['chains']} chains x {d['num_samples']} samples after {d['num_warmup']} warm-up; "
        "divergences "
        f"{d['divergences']}; r_hat max {max(d['r_hat'].values()):.3f}; n_eff min "
        f"{min(d['n_eff'].values()):.0f}"
    )
    for w in d["warnings"]:
        print(f"warning: {w}")
    if args.plot:
        path = os.path.splitext(args.plot)[0] + ".corner.png"
        corner_plot(post, path)
        print(f"wrote {path}")
    return post.to_json()


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit E', E'', G', G'', k_p to a CSV of impacts (see data/README.md)",
        epilog=FIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("csv", help="impacts CSV")
    add_convention_argument(p)
    _model_options(p)
    _constraint_options(p)
    _solver_options(p)
    _uncertainty_options(p)
    _output_options(p)
    p.set_defaults(func=cmd_fit)
