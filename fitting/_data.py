"""The CSV schema (docs/csv.md), its one reader for impacts and scenes, and the in-memory ``Impacts`` table."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os

import numpy as np
import pandas as pd

# observation column -> Rebound field
OBSERVATIONS = {
    "restitution": "restitution",
    "contact_time_s": "contact_time",
    "v_tangential_exit_mps": "v_tangential_exit",
    "spin_exit_radps": "spin_exit",
}
SIGMA_SUFFIX = "_sigma"
# The CSV schema, column -> unit: one table for impacts and scenes. docs/csv.md describes each column and is
# tested against it (tests/test_data.py); each observation may also have a column <observation>_sigma.
SCHEMA = {
    "radius_m": "m", "mass_kg": "kg", "density_kgm3": "kg/m^3", "v_normal_mps": "m/s", "v_tangential_mps": "m/s",
    "spin_radps": "rad/s", "restitution": "-", "contact_time_s": "s", "v_tangential_exit_mps": "m/s",
    "spin_exit_radps": "rad/s", "group": "label",
}
KNOWN_COLUMNS = set(SCHEMA) | {o + SIGMA_SUFFIX for o in OBSERVATIONS}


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
    group: np.ndarray | None = None  # labels of the optional "group" column (``viscoimpact sweep``)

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
        def b(v):
            return np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()
        unknown = set(observed) - set(OBSERVATIONS.values())
        if unknown:
            raise ValueError(f"unknown observations {sorted(unknown)}; use {sorted(OBSERVATIONS.values())}")
        sig = {k: (None if sigma is None or k not in sigma else b(sigma[k])) for k in observed}
        return cls(radius, b(mass), b(v_normal), b(v_tangential), b(spin), {k: b(v) for k, v in observed.items()}, sig)

    def subset(self, rows) -> "Impacts":
        rows = np.asarray(rows)
        def pick(a):
            return None if a is None else a[rows]
        return dataclasses.replace(
            self, radius=self.radius[rows], mass=self.mass[rows], v_normal=self.v_normal[rows],
            v_tangential=self.v_tangential[rows], spin=self.spin[rows],
            observed={k: v[rows] for k, v in self.observed.items()}, sigma={k: pick(v) for k, v in self.sigma.items()},
            group=pick(self.group),
        )


def _fail(path, msg):
    raise DataError(f"{path}: {msg}")


def read_header(path, first_line: str) -> tuple[str, list]:
    """The delimiter (";" when the first line has more semicolons than commas, else ",") and the stripped
    header; DataError for a duplicated column. Unknown columns are warned about (``warn_unknown_columns``)."""
    delimiter = ";" if first_line.count(";") > first_line.count(",") else ","
    header = [h.strip() for h in next(csv.reader(io.StringIO(first_line), delimiter=delimiter))]
    seen = {}
    for i, h in enumerate(header):
        if h in seen:
            _fail(path, f'row 1: duplicated column "{h}" (columns {seen[h] + 1} and {i + 1})')
        seen[h] = i
    warn_unknown_columns(path, header, KNOWN_COLUMNS)
    missing = [c for c in ("radius_m", "v_normal_mps") if c not in header]
    if "mass_kg" not in header and "density_kgm3" not in header:
        missing.append("mass_kg or density_kgm3")
    if missing:
        _fail(path, f"row 1: missing required column(s): {', '.join(missing)}")
    return delimiter, header


def numeric_column(path, frame, col, first_row, *, required, positive):
    """The column ``col`` of a frame of strings as floats (NaN where empty), vectorised; DataError naming the
    first bad row (numbered as a spreadsheet shows it, from ``first_row``) and the column."""
    cells = frame[col].astype(str).str.strip()
    values = pd.to_numeric(cells, errors="coerce").to_numpy(dtype=np.float64)
    empty = (cells == "").to_numpy()
    spelled = cells.str.lower().isin(["nan", "inf", "-inf", "+inf", "infinity", "-infinity"]).to_numpy()
    checks = [
        (required & empty, lambda i: "empty cell (a value is required)"),
        (~empty & np.isnan(values) & ~spelled, lambda i: f'"{cells.iloc[i]}" is not a number'),
        (~empty & ~np.isfinite(values), lambda i: f"{cells.iloc[i]} is not finite"),
    ]
    if positive:
        checks.append((np.isfinite(values) & ~(values > 0), lambda i: f"{values[i]:g} must be > 0"))
    for bad, message in checks:
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, f'row {first_row + i}, column "{col}": {message(i)}')
    return np.where(empty, np.nan, values)


def scene_columns(path, frame, header, first_row) -> dict:
    """radius, mass (or from density), v_normal, v_tangential, spin [SI] of a frame, validated."""
    def col(name, **kw):
        return numeric_column(path, frame, name, first_row, **kw)

    def optional(name):
        return np.nan_to_num(col(name, required=True, positive=False)) if name in header else np.zeros(len(frame))

    radius = col("radius_m", required=True, positive=True)
    if "mass_kg" in header:
        mass = col("mass_kg", required=True, positive=True)
    else:
        mass = 4.0 / 3.0 * math.pi * radius**3 * col("density_kgm3", required=True, positive=True)
    v_normal = col("v_normal_mps", required=True, positive=True)
    return dict(radius=radius, mass=mass, v_normal=v_normal, v_tangential=optional("v_tangential_mps"),
                spin=optional("spin_radps"))


def _observation(path, frame, col):
    """An observation column and its sigma column (or None), validated: restitution in (0, 1], contact time
    > 0, sigmas > 0 wherever the value is observed."""
    values = numeric_column(path, frame, col, 2, required=False, positive=False)
    bounds = {"restitution": ((values > 0) & (values <= 1), "must lie in (0, 1]"),
              "contact_time_s": (values > 0, "must be > 0")}
    if col in bounds:
        ok, text = bounds[col]
        bad = ~np.isnan(values) & ~ok
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, f'row {i + 2}, column "{col}": {values[i]:g} {text}')
    if col + SIGMA_SUFFIX not in frame.columns:
        return values, None
    sig = numeric_column(path, frame, col + SIGMA_SUFFIX, 2, required=False, positive=True)
    missing = ~np.isnan(values) & np.isnan(sig)
    if missing.any():
        i = int(np.argmax(missing))
        _fail(path, f'row {i + 2}, column "{col + SIGMA_SUFFIX}": empty, but "{col}" is observed')
    return values, sig


def _decoded(path) -> str:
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
    return text


def load_impacts(path) -> Impacts:
    """Read and validate an impacts CSV (comma or semicolon delimited, UTF-8 with or without BOM; the columns
    of ``SCHEMA``, docs/csv.md).

    Raises ``DataError`` naming the file, the row ("row N", the header being row 1) and the column.
    """
    path = os.fspath(path)
    text = _decoded(path)
    delimiter, header = read_header(path, text.splitlines()[0])
    frame = pd.read_csv(io.StringIO(text), sep=delimiter, dtype=str, keep_default_na=False, skipinitialspace=True)
    frame.columns = header
    if len(frame) == 0:
        _fail(path, "no data rows (only a header)")
    obs_cols = [c for c in OBSERVATIONS if c in frame.columns]
    if not obs_cols:
        _fail(path, f"row 1: no observation column; expected at least one of {', '.join(OBSERVATIONS)}")
    for c in frame.columns:
        if c.endswith(SIGMA_SUFFIX) and c[: -len(SIGMA_SUFFIX)] not in frame.columns:
            _fail(path, f'row 1: column "{c}" has no observation column "{c[: -len(SIGMA_SUFFIX)]}"')
    scene = scene_columns(path, frame, header, 2)
    observed, sigma = {}, {}
    for col in obs_cols:
        observed[OBSERVATIONS[col]], sigma[OBSERVATIONS[col]] = _observation(path, frame, col)
    if all(np.all(np.isnan(v)) for v in observed.values()):
        _fail(path, "no observed value in any row")
    group = frame["group"].str.strip().to_numpy() if "group" in frame.columns else None
    return Impacts(scene["radius"], scene["mass"], scene["v_normal"], scene["v_tangential"], scene["spin"],
                   observed, sigma, source=path, group=group)
