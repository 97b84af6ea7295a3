"""What every ``viscoimpact`` subcommand shares: exit codes, the bad-input error, the method and
NAME=VALUE parsers. Subcommand modules import this one, never ``cli`` (which imports them)."""

from __future__ import annotations

import os

import viscoimpact_jax as vi

from .._problem.arguments import UsageError as UsageError
from .._problem.arguments import parse_assignments as parse_assignments
from .._problem.arguments import strict_float as strict_float
from .._problem.priors import MAX_DEFORMATION, PRIOR_NAMES

EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED, EXIT_INADEQUATE = 0, 2, 3, 4
EXIT_PROCESS_LOST = 5  # a multi-process run lost one of its processes (no output is written)

METHODS = ("similarity", "numerical", "closed-form")


def method_from_name(name: str):
    """The method a --method value names (similarity, numerical, closed-form), with its default
    options."""
    methods = {
        "similarity": vi.Similarity,
        "numerical": vi.Numerical,
        "closed-form": vi.ClosedForm,
        "closed_form": vi.ClosedForm,
    }
    if name not in methods:
        raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {name!r}")
    return methods[name]()


def parse_bounds(items) -> dict:
    """--bounds k_p=LOW:HIGH (or k_p=none) -> {"k_p": (low, high) or None}; UsageError naming the
    item."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name != "k_p":
            raise UsageError(
                f"--bounds expects k_p=LOW:HIGH (or k_p=none), got {item!r}; a modulus known from "
                "elsewhere takes --prior or --fix"
            )
        if value.strip().lower() in ("none", "inf", "off"):
            out[name] = None
            continue
        lo, colon, hi = value.partition(":")
        try:
            bounds = (strict_float(lo), strict_float(hi))
        except ValueError:
            raise UsageError(
                f"--bounds {name}: {value!r} is not LOW:HIGH with two numbers"
            ) from None
        if not colon or not 0 < bounds[0] < bounds[1] < float("inf"):
            raise UsageError(f"--bounds {name}={value}: needs 0 < LOW < HIGH < inf")
        out[name] = bounds
    return out


def parse_priors(items) -> dict:
    """--prior NAME=VALUE:REL -> {name: (value, rel)}; UsageError naming the item."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        v, colon, rel = value.partition(":")
        try:
            pair = (strict_float(v), strict_float(rel))
        except ValueError:
            pair = None
        if not sep or not colon or pair is None:
            raise UsageError(
                f"--prior expects NAME=VALUE:REL (REL: the relative standard deviation, e.g. "
                f"E_storage=63e9:0.2), got {item!r}"
            )
        if name not in PRIOR_NAMES:
            raise UsageError(f"--prior {name}: priors apply to {', '.join(PRIOR_NAMES)}")
        if not (pair[0] > 0 and pair[1] > 0) or not all(abs(x) < float("inf") for x in pair):
            raise UsageError(f"--prior {name}={value}: VALUE and REL must be finite and > 0")
        if name in out:
            raise UsageError(f"--prior {name} is given twice")
        out[name] = pair
    return out


def parse_max_deformation(text):
    """--max-deformation X (X > 0) or none -> float or None."""
    if text is None:
        return MAX_DEFORMATION
    if str(text).strip().lower() in ("none", "inf", "off"):
        return None
    try:
        value = strict_float(text)
    except ValueError:
        raise UsageError(f"--max-deformation: {text!r} is not a number (or none)") from None
    if not 0 < value < float("inf"):
        raise UsageError(f"--max-deformation {text}: needs a number > 0 (x_m / R), or none")
    return value


INPUT_OPTIONS = (
    "csv",
    "scenes",
    "material",
)  # file arguments a subcommand reads (material: where a file)
OUTPUT_OPTIONS = ("json", "plot", "out", "export_out")  # file arguments it writes


def output_paths(args) -> list:
    """The files a command will write: its output options, and the corner plot beside --plot of a
    posterior."""
    out = [getattr(args, o) for o in OUTPUT_OPTIONS if getattr(args, o, None)]
    if getattr(args, "posterior", False) and getattr(args, "plot", None):
        out.append(os.path.splitext(args.plot)[0] + ".corner.png")
    return out


def _identity(path):
    """What a path names: (device, inode) of an existing file (hard links and symbolic links alike),
    else its fully resolved path."""
    try:
        st = os.stat(path)
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.realpath(path))


def guard_files(args) -> None:
    """UsageError where an output would replace an input (the same file through any symbolic or hard
    link, compared by os.stat and realpath), or where two outputs name one file."""
    inputs = [getattr(args, o) for o in INPUT_OPTIONS if getattr(args, o, None)]
    inputs = [p for p in inputs if os.path.exists(p)]  # --material NAME=VALUE is no file
    seen = {}
    for path in inputs:
        seen.setdefault(_identity(path), ("input", path))
        seen.setdefault(("path", os.path.realpath(path)), ("input", path))
    for path in output_paths(args):
        for key in {_identity(path), ("path", os.path.realpath(path))}:
            if key in seen:
                kind, other = seen[key]
                if kind == "input":
                    raise UsageError(
                        f"refusing to overwrite the input file {other} with the output {path}"
                    )
                raise UsageError(f"refusing to write two outputs to one file: {other} and {path}")
        seen[_identity(path)] = seen[("path", os.path.realpath(path))] = ("output", path)


def add_convention_argument(p) -> None:
    """--convention lab|paper: how a CSV's velocity columns read (docs/csv.md, "Signs")."""
    p.add_argument(
        "--convention",
        choices=("lab", "paper"),
        default="lab",
        help="lab (default): the CSV gives the centre's velocities (v_tangential_center_mps, or "
        "v_tangential_mps without spin); paper: v_tangential_mps is the paper's V0y = v_t - R "
        "omega, the contact point's, even with spin",
    )
