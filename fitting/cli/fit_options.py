"""The options of ``viscoimpact fit``, in --help's groups, and its epilog (the exit codes)."""

from __future__ import annotations

FIT_EPILOG = """exit codes:
  0  converged, and the model describes the data (or it cannot be judged: no sigmas, no trend)
  2  bad input (one line naming the file, row and column)
  3  not converged
  4  converged, but the model does not describe the data: chi^2 (p < 1e-3), a residual trend against
     v_normal, the incidence angle or the radius (p < 1e-3), rows the method cannot reach, or rows
     outside the domain at the optimum; the report says which"""


def _model_options(p) -> None:
    """--help's group for the model: method, material model, what is fixed or tied."""
    g = p.add_argument_group("model")
    g.add_argument(
        "--method",
        default="similarity",
        help="similarity (default: the nonlinear Eqs. 25, 53 at close to closed-form cost), "
        "numerical "
        "(adaptive integration of the same equations), or closed-form (the paper's approximation: "
        "biased, see docs/accuracy.md)",
    )
    g.add_argument(
        "--material-model",
        default="constant",
        help="constant (default: the paper's constant moduli), kelvin-voigt, zener, "
        "fractional-zener, "
        "prony:N (N log-spaced relaxation times), or compare (fit them all, recommend the lowest "
        "BIC among those that describe the data); see docs/rate.md",
    )
    g.add_argument(
        "--fix",
        action="append",
        metavar="NAME=VALUE",
        help="hold a parameter, e.g. --fix k_p=1.4142 (repeatable); "
        "--fix friction=0.09 holds a Coulomb limit (needs --method numerical)",
    )
    g.add_argument(
        "--fit-friction",
        action="store_true",
        help="fit the Coulomb coefficient mu too (needs --method numerical)",
    )
    g.add_argument(
        "--tie-poisson",
        type=float,
        metavar="NU",
        help="tie G' = E' / (2 (1 + NU)); with a rate model G*(omega) = E*(omega) / (2 (1 + NU))",
    )


def _constraint_options(p) -> None:
    """--help's group for the plausible region: bounds, deformation limit, priors, holds."""
    g = p.add_argument_group("constraints")
    g.add_argument(
        "--bounds",
        action="append",
        metavar="k_p=LOW:HIGH",
        help="the range of a fitted k_p, a bound through the parameterization (default k_p=0.5:4); "
        "k_p=none: unbounded",
    )
    g.add_argument(
        "--max-deformation",
        metavar="X",
        default=None,
        help="the largest max_compression / radius of a valid row (default 0.1, the paper's "
        "small-deformation premise); rows beyond it are invalid in the loss; none: no limit",
    )
    g.add_argument(
        "--prior",
        action="append",
        metavar="NAME=VALUE:REL",
        help="a log-normal prior (median VALUE, relative standard deviation REL) on E_storage, "
        "E_loss, "
        "G_storage, G_loss, k_p or friction, e.g. --prior E_storage=63e9:0.2 (repeatable)",
    )
    g.add_argument(
        "--no-hold",
        action="store_true",
        help="report every free parameter as fitted; by default a parameter the data and priors do "
        "not determine is held at a stated value and marked 'held'",
    )
    g.add_argument(
        "--drop-unreachable",
        action="store_true",
        help="leave out rows whose observations the method cannot produce at any parameter value "
        "(without it, such rows make the fit exit 4)",
    )


def _solver_options(p) -> None:
    """--help's group for the solver: optimizer, starts, steps."""
    g = p.add_argument_group("solver")
    g.add_argument(
        "--optimizer",
        default=None,
        help="lm (default: trust-region Levenberg-Marquardt), lbfgs (optax L-BFGS; slower end to "
        "end) "
        "or optimistix (optimistix's LevenbergMarquardt, for comparison; slower end to end)",
    )
    g.add_argument(
        "--starts", type=int, default=None, help="number of vmapped multi-starts (default 1)"
    )
    g.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="optimizer steps (default 500; 200 for a rate-dependent model)",
    )


def _uncertainty_options(p) -> None:
    """--help's group for error bars beyond Gauss-Newton: bootstrap and posterior."""
    g = p.add_argument_group("uncertainty")
    g.add_argument(
        "--bootstrap",
        type=int,
        metavar="N",
        default=0,
        help="N bootstrap refits in one vmapped program: 68 %% and 95 %% percentile intervals, in "
        "the "
        "report and the JSON's intervals block (docs/fitting.md)",
    )
    g.add_argument(
        "--bootstrap-kind",
        default=None,
        choices=("cases", "residuals"),
        help="resample rows (cases, default) or the fit's residuals",
    )
    g.add_argument(
        "--posterior",
        action="store_true",
        help="NUTS posterior samples (numpyro: pip install 'viscoimpact-jax[bayes]'): intervals, "
        "r_hat, "
        "n_eff, divergences; with --plot also a corner plot FILE.corner.png",
    )
    g.add_argument(
        "--samples", type=int, default=None, help="posterior samples per chain (default 1000)"
    )
    g.add_argument(
        "--warmup", type=int, default=None, help="posterior warm-up steps per chain (default 500)"
    )
    g.add_argument("--chains", type=int, default=None, help="posterior chains (default 2)")


def _output_options(p) -> None:
    """--help's group for what is written besides the report."""
    g = p.add_argument_group("output")
    g.add_argument(
        "--json",
        metavar="FILE",
        help="write the whole result: parameters (k_h included), std errors, "
        "fixed, method, optimizer, chi2, p_value, adequate, invalid rows",
    )
    g.add_argument(
        "--plot",
        metavar="FILE.png",
        help="measured against predicted, and the residuals against "
        "v_normal, the incidence angle and the radius",
    )
    g.add_argument("--quiet", action="store_true", help="no progress lines")
