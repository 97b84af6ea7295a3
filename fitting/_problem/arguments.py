"""The bad-input error and the parsers of numbers and NAME=VALUE items that the library and the CLI
share."""

from __future__ import annotations


class UsageError(ValueError):
    """Bad input: printed as one line, exit code 2."""


def strict_float(text) -> float:
    """A float from text as a person writes it: digits, a sign, a point, an exponent; also inf and
    nan. No underscores (Python's float reads "1_4" as 14). ValueError otherwise."""
    t = str(text).strip()
    if "_" in t or not t:
        raise ValueError(f"{text!r} is not a number")
    return float(t)


def parse_assignments(items, option: str, expected: str = "NAME=VALUE") -> dict:
    """NAME=VALUE strings -> {name: float}; UsageError naming the option and the bad item, a
    repeated name or a value that is not a finite number."""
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
