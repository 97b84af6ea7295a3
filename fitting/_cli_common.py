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


def parse_assignments(items, option: str, expected: str = "NAME=VALUE") -> dict:
    """NAME=VALUE strings -> {name: float}; UsageError naming the option and the bad item."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"{option} expects {expected}, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"{option} {name.strip()}: {value!r} is not a number") from None
    return out
