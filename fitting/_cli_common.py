"""What every ``viscoimpact`` subcommand shares: exit codes, the bad-input error, the method and NAME=VALUE
parsers. Subcommand modules import this one, never ``cli`` (which imports them)."""

from __future__ import annotations

EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED, EXIT_INADEQUATE = 0, 2, 3, 4
EXIT_PROCESS_LOST = 5  # a multi-process run lost one of its processes (no output is written)

METHODS = ("similarity", "numerical", "closed-form")


class UsageError(ValueError):
    """Bad input: printed as one line, exit code 2."""


def method_from_name(name: str):
    """The method a --method value names (similarity, numerical, closed-form), with its default options."""
    import viscoimpact_jax as vi

    methods = {"similarity": vi.Similarity, "numerical": vi.Numerical, "closed-form": vi.ClosedForm,
               "closed_form": vi.ClosedForm}
    if name not in methods:
        raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {name!r}")
    return methods[name]()


def strict_float(text) -> float:
    """A float from text as a person writes it: digits, a sign, a point, an exponent; also inf and nan. No
    underscores (Python's float reads "1_4" as 14). ValueError otherwise."""
    t = str(text).strip()
    if "_" in t or not t:
        raise ValueError(f"{text!r} is not a number")
    return float(t)


def parse_assignments(items, option: str, expected: str = "NAME=VALUE") -> dict:
    """NAME=VALUE strings -> {name: float}; UsageError naming the option and the bad item, a repeated name or a
    value that is not a finite number."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UsageError(f"{option} expects {expected}, got {item!r}")
        try:
            number = strict_float(value)
        except ValueError:
            raise UsageError(f"{option} {name}: {value!r} is not a number") from None
        if name in out:
            raise UsageError(f"{option} {name} is given twice")
        if number != number:  # NaN
            raise UsageError(f"{option} {name}: {value.strip()} is not a number")
        out[name] = number
    return out
