"""The impacts CSV: schema, validation, and the in-memory ``Impacts`` table (see data/README.md)."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os

import numpy as np
import pandas as pd

INPUT_COLUMNS = ("radius_m", "mass_kg", "density_kgm3", "v_normal_mps", "v_tangential_mps", "spin_radps")
# observation column -> Rebound field
OBSERVATIONS = {
    "restitution": "restitution",
    "contact_time_s": "contact_time",
    "v_tangential_exit_mps": "v_tangential_exit",
    "spin_exit_radps": "spin_exit",
}
SIGMA_SUFFIX = "_sigma"
KNOWN_COLUMNS = set(INPUT_COLUMNS) | set(OBSERVATIONS) | {o + SIGMA_SUFFIX for o in OBSERVATIONS}


class DataError(ValueError):
    """A problem with an impacts file; the message names the file, the row (header = row 1) and the column."""


class UnknownColumnWarning(UserWarning):
    """A CSV column that no reader uses (often a misspelling); the message suggests the closest known name."""


def warn_unknown_columns(path, header, known) -> None:
    """Warn once per column of ``header`` that is not in ``known``, with the closest known name if any."""
    import difflib
    import warnings

    for h in header:
        if h not in known:
            close = difflib.get_close_matches(h, sorted(known), n=1, cutoff=0.6)
            hint = f'; did you mean "{close[0]}"?' if close else ""
            warnings.warn(f'{path}: row 1: column "{h}" is not used{hint}', UnknownColumnWarning, stacklevel=3)


@dataclasses.dataclass(frozen=True)
class Impacts:
    """Validated impacts. Arrays have one entry per row; unobserved values are NaN.

    radius [m], mass [kg], v_normal [m/s], v_tangential [m/s], spin [rad/s];
    observed: Rebound field name -> values; sigma: Rebound field name -> 1-sigma values, or None.
    """

    radius: np.ndarray
    mass: np.ndarray
    v_normal: np.ndarray
    v_tangential: np.ndarray
    spin: np.ndarray
    observed: dict
    sigma: dict
    source: str = "<arrays>"

    @property
    def n_rows(self) -> int:
        return int(self.radius.shape[0])

    @property
    def observables(self) -> tuple[str, ...]:
        return tuple(self.observed)

    @classmethod
    def from_arrays(cls, radius, mass, v_normal, v_tangential=0.0, spin=0.0, *, sigma=None, **observed) -> "Impacts":
        """Build from arrays (SI units); observations as keyword arguments named like Rebound fields."""
        radius = np.atleast_1d(np.asarray(radius, dtype=np.float64))
        n = radius.shape[0]
        b = lambda v: np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()  # noqa: E731
        unknown = set(observed) - set(OBSERVATIONS.values())
        if unknown:
            raise ValueError(f"unknown observations {sorted(unknown)}; use {sorted(OBSERVATIONS.values())}")
        sig = {k: (None if sigma is None or k not in sigma else b(sigma[k])) for k in observed}
        return cls(radius, b(mass), b(v_normal), b(v_tangential), b(spin), {k: b(v) for k, v in observed.items()}, sig)

    def subset(self, rows) -> "Impacts":
        rows = np.asarray(rows)
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return dataclasses.replace(
            self, radius=self.radius[rows], mass=self.mass[rows], v_normal=self.v_normal[rows],
            v_tangential=self.v_tangential[rows], spin=self.spin[rows],
            observed={k: v[rows] for k, v in self.observed.items()}, sigma={k: pick(v) for k, v in self.sigma.items()},
        )


def _fail(path, msg):
    raise DataError(f"{path}: {msg}")


def load_impacts(path) -> Impacts:
    """Read and validate an impacts CSV (comma or semicolon delimited, UTF-8 with or without BOM).

    Raises ``DataError`` naming the file, the row ("row N", the header being row 1) and the column.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        _fail(path, f"not UTF-8 text ({e.reason} at byte {e.start})")
    if not text.strip():
        _fail(path, "the file is empty (expected a header row and at least one data row)")
    first = text.splitlines()[0]
    delimiter = ";" if first.count(";") > first.count(",") else ","
    header = next(csv.reader(io.StringIO(first), delimiter=delimiter))
    header = [h.strip() for h in header]
    seen = {}
    for i, h in enumerate(header):
        if h in seen:
            _fail(path, f'row 1: duplicated column "{h}" (columns {seen[h] + 1} and {i + 1})')
        seen[h] = i
    warn_unknown_columns(path, header, KNOWN_COLUMNS)
    frame = pd.read_csv(io.StringIO(text), sep=delimiter, dtype=str, keep_default_na=False, skipinitialspace=True)
    frame.columns = header
    if len(frame) == 0:
        _fail(path, "no data rows (only a header)")
    missing = [c for c in ("radius_m", "v_normal_mps", "v_tangential_mps") if c not in frame.columns]
    if "mass_kg" not in frame.columns and "density_kgm3" not in frame.columns:
        missing.append("mass_kg or density_kgm3")
    if missing:
        _fail(path, f"row 1: missing required column(s): {', '.join(missing)}")
    obs_cols = [c for c in OBSERVATIONS if c in frame.columns]
    if not obs_cols:
        _fail(path, f"row 1: no observation column; expected at least one of {', '.join(OBSERVATIONS)}")
    for c in frame.columns:
        if c.endswith(SIGMA_SUFFIX) and c[: -len(SIGMA_SUFFIX)] not in frame.columns:
            _fail(path, f'row 1: column "{c}" has no observation column "{c[: -len(SIGMA_SUFFIX)]}"')

    def numeric(col, required):
        cells = frame[col].str.strip()
        values = np.full(len(cells), np.nan)
        for i, cell in enumerate(cells):
            row = i + 2
            if cell == "":
                if required:
                    _fail(path, f'row {row}, column "{col}": empty cell (a value is required)')
                continue
            try:
                v = float(cell)
            except ValueError:
                _fail(path, f'row {row}, column "{col}": "{cell}" is not a number')
            if not math.isfinite(v):
                _fail(path, f'row {row}, column "{col}": {cell} is not finite')
            values[i] = v
        return values

    def positive(col, values):
        for i, v in enumerate(values):
            if not np.isnan(v) and not v > 0:
                _fail(path, f'row {i + 2}, column "{col}": {v:g} must be > 0')

    radius = numeric("radius_m", True)
    positive("radius_m", radius)
    if "mass_kg" in frame.columns:
        mass = numeric("mass_kg", True)
        positive("mass_kg", mass)
    else:
        density = numeric("density_kgm3", True)
        positive("density_kgm3", density)
        mass = 4.0 / 3.0 * math.pi * radius**3 * density
    v_normal = numeric("v_normal_mps", True)
    positive("v_normal_mps", v_normal)
    v_tangential = numeric("v_tangential_mps", True)
    spin = numeric("spin_radps", True) if "spin_radps" in frame.columns else np.zeros(len(frame))

    observed, sigma = {}, {}
    for col in obs_cols:
        values = numeric(col, False)
        field = OBSERVATIONS[col]
        for i, v in enumerate(values):
            if np.isnan(v):
                continue
            if col == "restitution" and not 0 < v <= 1:
                _fail(path, f'row {i + 2}, column "{col}": {v:g} must lie in (0, 1]')
            if col == "contact_time_s" and not v > 0:
                _fail(path, f'row {i + 2}, column "{col}": {v:g} must be > 0')
        observed[field] = values
        sig = None
        if col + SIGMA_SUFFIX in frame.columns:
            sig = numeric(col + SIGMA_SUFFIX, False)
            for i, (s, v) in enumerate(zip(sig, values)):
                if not np.isnan(v) and np.isnan(s):
                    _fail(path, f'row {i + 2}, column "{col + SIGMA_SUFFIX}": empty, but "{col}" is observed')
                if not np.isnan(s) and not s > 0:
                    _fail(path, f'row {i + 2}, column "{col + SIGMA_SUFFIX}": {s:g} must be > 0')
        sigma[field] = sig
    if all(np.all(np.isnan(v)) for v in observed.values()):
        _fail(path, "no observed value in any row")
    return Impacts(radius, mass, v_normal, v_tangential, spin, observed, sigma, source=path)
