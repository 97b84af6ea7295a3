"""The ``viscoimpact`` command line.

Exit codes: 0 success (a fit converged and describes the data, or cannot be judged without sigmas);
2 bad input (one line naming the file, row and column, or the parameter and its bound); 3 a fit did
not converge; 4 a fit converged but the model does not describe the data (chi^2, a residual trend,
unreachable or invalid rows; the report says which), or ``simulate --strict`` met invalid rows.
Anything else is a bug: exit 1 with a traceback.

JAX's persistent compilation cache is on for the CLI (``compilation_cache_dir``), and the fit's
programs are stored there as exported programs (``fitting._compile.stored``): VISCOIMPACT_CACHE_DIR
names the folder, VISCOIMPACT_CACHE_DIR=off turns both off."""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import jax

import viscoimpact_jax as vi
from viscoimpact_jax import _example, _io

from .._compile import sealed as _sealed
from .._compile import stored as _serialized
from .._problem.data import DataError
from .._problem.errors import FitInputError
from . import batch as _cli_batch
from . import export as _cli_export
from . import fit as _cli_fit
from . import rate as _cli_rate
from .common import (
    EXIT_BAD_INPUT,
    EXIT_INADEQUATE,
    EXIT_OK,
    EXIT_PROCESS_LOST,
    UsageError,
    guard_files,
)
from .common import method_from_name as _method
from .processes import ProcessGroupError


def _enable_x64() -> None:

    jax.config.update("jax_enable_x64", True)


def compilation_cache_dir(environ=None):
    """Where the CLI keeps JAX's persistent compilation cache: $VISCOIMPACT_CACHE_DIR, else
    $XDG_CACHE_HOME/viscoimpact, else ~/.cache/viscoimpact; None when VISCOIMPACT_CACHE_DIR=off."""
    env = os.environ if environ is None else environ
    chosen = env.get("VISCOIMPACT_CACHE_DIR")
    if chosen == "off":
        return None
    if chosen:
        return chosen
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "viscoimpact")


def _enable_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache (before the first JAX operation): a second run of
    the same job skips XLA compilation. Every program is cached, however fast it compiles: with
    JAX's default floor (1 s) or 0.2 s the small ones (the CSV's unpacking, the p-values' special
    functions) were compiled again in every run, 0.9 s of a warm fit
    (docs/devdocs/design-log.md)."""

    path = compilation_cache_dir()
    if path is not None:
        try:
            # 0700: JAX's cache files beside the programs are the user's alone
            _sealed.private_folder(path)
        except OSError:
            pass  # JAX's cache warns for itself; the programs' store says why below
    # the fit's programs, stored traced and lowered next to the cache (None: off)
    _serialized.enable(path)
    if path is None:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def cmd_example(args) -> int:

    material, scene = _example.paper_example()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", vi.LargeDeformationWarning)
        rebound = vi.simulate(material, scene)
    traj = vi.trajectory(material, scene, _example.sample_times(rebound))
    rows = _example.example_rows(rebound, traj, scene)
    print(
        "Worked example of section 5 (Goloshchapov 2019), plain reading (the printed paper with "
        "its typos corrected)"
    )
    print(f"{'quantity':<22} {'unit':<4} {'printed':>9} {'computed':>11} {'rel.diff':>9}  status")
    for r in rows:
        print(
            f"{r['quantity']:<22} {r['unit']:<4} {r['printed']:>9g} {r['computed']:>11.6g} "
            f"{r['rel_diff'] * 100:>8.2f}%  {r['status']}"
        )
    for w in caught:
        print(f"note: {w.message}")
    print(
        f"friction_required = {float(rebound.friction_required):.6g}: the closed-form solution "
        "does not slide for a "
        "Coulomb friction mu at or above it (docs/model.md, 'Sliding')"
    )
    if args.method not in ("closed-form", "closed_form"):
        num = _method(args.method)
        with warnings.catch_warnings():  # the large-deformation note is printed above
            warnings.simplefilter("ignore", vi.LargeDeformationWarning)
            rn = vi.simulate(material, scene, method=num)
        print(f"\nClosed form against the nonlinear Eqs. (25), (53) ({args.method}):")
        print(f"{'observable':<22} {'closed form':>12} {args.method:>12} {'rel.diff':>9}")
        for f in (
            "restitution",
            "contact_time",
            "compression_time",
            "max_compression",
            "v_tangential_exit",
            "spin_exit",
            "friction_required",
        ):
            a, b = float(getattr(rebound, f)), float(getattr(rn, f))
            print(f"{f:<22} {a:>12.6g} {b:>12.6g} {(a - b) / b * 100:>8.2f}%")
    if args.json:
        data = _example.example_json(rebound, traj)
        data["printed_comparison"] = rows
        _io.atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    if args.plot:
        _example.plot_figure3(material, scene, rebound, args.plot)
        print(f"wrote {args.plot}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="viscoimpact",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("example", help="reproduce the worked example of section 5 of the paper")
    ex.add_argument(
        "--method",
        default="closed-form",
        help="closed-form (default: the paper's numbers), or similarity / numerical: side by side",
    )
    ex.add_argument(
        "--json", metavar="FILE", help="write the Rebound fields and sampled displacements"
    )
    ex.add_argument("--plot", metavar="FILE.png", help="draw the paper's Figure 3")
    ex.set_defaults(func=cmd_example)
    _register_optional(sub)
    return parser


def _register_optional(sub) -> None:
    """Subcommands that live in other modules (fit, sensitivity, simulate)."""
    _cli_fit.register(sub)
    _cli_batch.register(sub)
    _cli_rate.register(sub)
    _cli_export.register(sub)


def _input_errors() -> tuple:
    """The exceptions that mean bad input (exit 2): the CLI's own, the CSV readers', the model's
    domain errors, files that cannot be read or written. Any other ValueError is a bug and keeps its
    traceback."""

    return (UsageError, DataError, FitInputError, vi.DomainError, OSError)


def main(argv=None) -> int:

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        guard_files(args)
    except UsageError as e:
        print(f"viscoimpact: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _enable_x64()
    _enable_compilation_cache()
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            return args.func(args)
    except _input_errors() as e:
        print(f"viscoimpact: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except vi.SolverError as e:
        print(f"viscoimpact: error: the model gave no valid result: {e}", file=sys.stderr)
        return EXIT_INADEQUATE
    except ProcessGroupError as e:
        # JAX's exit handler would wait on a shutdown barrier that the lost process never reaches,
        # and abort
        print(f"viscoimpact: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_PROCESS_LOST)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"viscoimpact: warning: {message}", file=sys.stderr)
