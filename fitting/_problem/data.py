"""The CSV schema (docs/csv.md), the impacts reader and the checks it shares with the scene reader,
and the in-memory ``Impacts`` table."""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import warnings

import numpy as np

from viscoimpact_jax._observables import lab_defined

from .csv import MAX_FIT_ROWS, Rows, _fail, count_rows, strict_floats
from .csv import DataError as DataError
from .velocity import VELOCITY_COLUMNS, check_velocity_header, velocity_columns

# observation column -> Rebound field
OBSERVATIONS = {
    "restitution": "restitution",
    "contact_time_s": "contact_time",
    "v_tangential_exit_mps": "v_tangential_exit",
    "spin_exit_radps": "spin_exit",
    "beta": "beta",
    "rebound_angle_deg": "rebound_angle",
    "tangential_restitution": "tangential_restitution",
}
SIGMA_SUFFIX = "_sigma"
SIGMA_RTOL_MIN = (
    1e-12  # a sigma below this fraction of its value is no measurement (its residuals overflow)
)
# The CSV schema, column -> unit: one table for impacts and scenes. docs/csv.md describes each
# column and is tested against it (tests/test_data.py); each observation may also have a column
# <observation>_sigma.
SCHEMA = {
    "radius_m": "m",
    "mass_kg": "kg",
    "density_kgm3": "kg/m^3",
    "radius_2_m": "m",
    "mass_2_kg": "kg",
    "density_2_kgm3": "kg/m^3",
    "spin_2_radps": "rad/s",
    **VELOCITY_COLUMNS,
    "restitution": "-",
    "contact_time_s": "s",
    "v_tangential_exit_mps": "m/s",
    "spin_exit_radps": "rad/s",
    "beta": "-",
    "rebound_angle_deg": "deg",
    "tangential_restitution": "-",
    "group": "label",
}
KNOWN_COLUMNS = set(SCHEMA) | {o + SIGMA_SUFFIX for o in OBSERVATIONS}


class UnknownColumnWarning(UserWarning):
    """A CSV column that no reader uses (often a misspelling); the message suggests the closest
    known name."""


def warn_unknown_columns(path, header, known) -> None:
    """Warn once per column of ``header`` that is not in ``known``, with the closest known name if
    any."""
    for h in header:
        if h not in known:
            close = difflib.get_close_matches(h, sorted(known), n=1, cutoff=0.6)
            hint = f'; did you mean "{close[0]}"?' if close else ""
            warnings.warn(
                f'{path}: row 1: column "{h}" is not used{hint}', UnknownColumnWarning, stacklevel=3
            )


@dataclasses.dataclass(frozen=True)
class Impacts:
    """Validated impacts. Arrays have one entry per row; unobserved values are NaN.

    radius [m], mass [kg], v_normal [m/s], v_tangential [m/s], spin [rad/s], in the lab's
    convention (``viscoimpact_jax.Scene``: the centre's velocity, topspin positive);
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
    csv_rows: np.ndarray | None = (
        None  # each row's number in its CSV (header = row 1; blank lines skipped)
    )

    @property
    def n_rows(self) -> int:
        return int(self.radius.shape[0])

    @property
    def observables(self) -> tuple[str, ...]:
        return tuple(self.observed)

    @property
    def v_contact(self) -> np.ndarray:
        """The contact point's incoming tangential velocity [m/s], v_t - R omega: the paper's V0y
        (``viscoimpact_jax.Scene.v_contact``)."""
        return self.v_tangential - self.radius * self.spin

    @classmethod
    def from_arrays(
        cls, radius, mass, v_normal, v_tangential=0.0, spin=0.0, *, sigma=None, **observed
    ) -> "Impacts":
        """Build from arrays (SI units); observations as keyword arguments named like Rebound
        fields."""
        radius = np.atleast_1d(np.asarray(radius, dtype=np.float64))
        n = radius.shape[0]

        def b(v):
            return np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()

        unknown = set(observed) - set(OBSERVATIONS.values())
        if unknown:
            raise ValueError(
                f"unknown observations {sorted(unknown)}; use {sorted(OBSERVATIONS.values())}"
            )
        sig = {k: (None if sigma is None or k not in sigma else b(sigma[k])) for k in observed}
        return cls(
            radius,
            b(mass),
            b(v_normal),
            b(v_tangential),
            b(spin),
            {k: b(v) for k, v in observed.items()},
            sig,
        )

    def subset(self, rows) -> "Impacts":
        rows = np.asarray(rows)

        def pick(a):
            return None if a is None else a[rows]

        return dataclasses.replace(
            self,
            radius=self.radius[rows],
            mass=self.mass[rows],
            v_normal=self.v_normal[rows],
            v_tangential=self.v_tangential[rows],
            spin=self.spin[rows],
            observed={k: v[rows] for k, v in self.observed.items()},
            sigma={k: pick(v) for k, v in self.sigma.items()},
            group=pick(self.group),
            csv_rows=pick(self.csv_rows),
        )


def check_header(path, header, line=1) -> None:
    """DataError for a duplicated or missing required column of ``header`` (on row ``line``);
    unknown columns are warned about (``warn_unknown_columns``)."""
    seen = {}
    for i, h in enumerate(header):
        if h in seen:
            _fail(path, f'row {line}: duplicated column "{h}" (columns {seen[h] + 1} and {i + 1})')
        seen[h] = i
    warn_unknown_columns(path, header, KNOWN_COLUMNS)
    missing = [] if "radius_m" in header else ["radius_m"]
    if "mass_kg" not in header and "density_kgm3" not in header:
        missing.append("mass_kg or density_kgm3")
    missing += check_velocity_header(path, header, line)
    pair = [c for c in ("mass_2_kg", "density_2_kgm3", "spin_2_radps") if c in header]
    if pair and PAIR_RADIUS not in header:
        missing.append(f"radius_2_m (the second sphere of {', '.join(pair)})")
    if PAIR_RADIUS in header and "mass_2_kg" not in header and "density_2_kgm3" not in header:
        missing.append("mass_2_kg or density_2_kgm3 (the second sphere)")
    if missing:
        _fail(path, f"row {line}: missing required column(s): {', '.join(missing)}")


def numeric_column(path, frame, col, rows, *, required, positive):
    """The column ``col`` of a table of strings (a dict of columns) as floats (NaN where empty),
    parsed strictly (``_csv.strict_floats``); DataError naming the first bad row (its line:
    ``rows``) and the column."""
    cells = np.char.strip(np.asarray(frame[col], dtype=str))
    empty = cells == ""
    values, unparsed = strict_floats(cells, empty)
    checks = [
        (required & empty, lambda i: "empty cell (a value is required)"),
        (unparsed, lambda i: f'"{cells[i]}" is not a number'),
        (~empty & ~unparsed & ~np.isfinite(values), lambda i: f"{cells[i]} is not finite"),
    ]
    if positive:
        checks.append((np.isfinite(values) & ~(values > 0), lambda i: f"{values[i]:g} must be > 0"))
    for bad, message in checks:
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, f'row {int(rows[i])}, column "{col}": {message(i)}')
    return values


def scene_columns(path, frame, header, rows, convention="lab") -> dict:
    """radius, mass (or from density), v_normal, v_tangential, spin [SI] of a frame, validated, in
    the lab's convention (the centre's velocities; ``fitting._problem.velocity`` reads the columns
    a file gives, under ``convention``, "lab" or "paper")."""

    def col(name, positive=False):
        if name not in header:
            return np.zeros(len(rows))
        return numeric_column(path, frame, name, rows, required=True, positive=positive)

    col.header = header
    radius, mass = _sphere(col, header, "")
    velocity = velocity_columns(path, col, rows, radius, convention)
    if PAIR_RADIUS not in header:
        return dict(radius=radius, mass=mass, **velocity)
    # two spheres: the effective sphere of viscoimpact_jax.Scene.pair
    radius_2, mass_2 = _sphere(col, header, "_2")
    R, m = radius * radius_2 / (radius + radius_2), mass * mass_2 / (mass + mass_2)
    spin = (radius * velocity["spin"] + radius_2 * col("spin_2_radps")) / R
    return dict(
        radius=R,
        mass=m,
        v_normal=velocity["v_normal"],
        v_tangential=velocity["v_tangential"],
        spin=spin,
    )


PAIR_RADIUS = "radius_2_m"


def _sphere(col, header, suffix) -> tuple:
    """radius [m] and mass [kg] (or from the density) of sphere ``suffix`` ("" or "_2")."""
    radius = col(f"radius{suffix}_m", positive=True)
    if f"mass{suffix}_kg" in header:
        return radius, col(f"mass{suffix}_kg", positive=True)
    return radius, 4.0 / 3.0 * math.pi * radius**3 * col(f"density{suffix}_kgm3", positive=True)


def _observation(path, frame, col, rows):
    """An observation column and its sigma column (or None), validated: restitution in (0, 1],
    contact time > 0, sigmas > 0 wherever the value is observed."""
    values = numeric_column(path, frame, col, rows, required=False, positive=False)
    bounds = {
        "restitution": ((values > 0) & (values <= 1), "must lie in (0, 1]"),
        "contact_time_s": (values > 0, "must be > 0"),
    }
    if col in bounds:
        ok, text = bounds[col]
        bad = ~np.isnan(values) & ~ok
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, f'row {int(rows[i])}, column "{col}": {values[i]:g} {text}')
    if col + SIGMA_SUFFIX not in frame:
        return values, None
    sig = numeric_column(path, frame, col + SIGMA_SUFFIX, rows, required=False, positive=True)
    missing = ~np.isnan(values) & np.isnan(sig)
    if missing.any():
        i = int(np.argmax(missing))
        _fail(
            path,
            f'row {int(rows[i])}, column "{col + SIGMA_SUFFIX}": empty, but "{col}" is observed',
        )
    exact = ~np.isnan(values) & (sig < SIGMA_RTOL_MIN * np.abs(values))
    if exact.any():
        i = int(np.argmax(exact))
        _fail(
            path,
            f'row {int(rows[i])}, column "{col + SIGMA_SUFFIX}": {sig[i]:g} is below '
            f"{SIGMA_RTOL_MIN:g} "
            f"of the value {values[i]:g}: no measurement is that exact",
        )
    return values, sig


def _table(path) -> tuple[list, dict, np.ndarray]:
    """The header, the columns of strings {name: (n,) str array} and each row's line number of an
    impacts CSV, through the one reader (``fitting._problem.csv``). A file of more than MAX_FIT_ROWS
    rows is refused: a fit holds every row in memory."""
    lines = count_rows(path)
    if lines > MAX_FIT_ROWS:
        _fail(
            path,
            f"{lines:,} rows: more than a fit takes ({MAX_FIT_ROWS:,}); fit a sample of the rows, "
            "or "
            "split the file (viscoimpact simulate streams files of any size)",
        )
    with Rows(path) as table:
        if table.header is None:
            _fail(path, "the file is empty (expected a header row and at least one data row)")
        check_header(path, table.header, table.header_line)
        parts = list(table.chunks(MAX_FIT_ROWS + 1))
    if not parts:
        _fail(path, "no data rows (only a header)")
    rows, frame = parts[0]
    return table.header, frame, rows


UNDEFINED = {
    "beta": "the contact point does not slide in (v_t - R omega = 0)",
    "tangential_restitution": "the centre has no incoming tangential velocity",
}


def _check_defined(path, observed, scene, rows) -> None:
    """DataError for a lab observable observed where it is undefined (its denominator is 0)."""
    column = {v: k for k, v in OBSERVATIONS.items()}
    for name, why in UNDEFINED.items():
        if name not in observed:
            continue
        defined = lab_defined(name, scene["radius"], scene["v_tangential"], scene["spin"], xp=np)
        bad = ~np.isnan(observed[name]) & ~defined
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, f'row {int(rows[i])}, column "{column[name]}": undefined where {why}')


def load_impacts(path, convention="lab") -> Impacts:
    """Read and validate an impacts CSV (comma or semicolon delimited, UTF-8 with or without BOM;
    the columns of ``SCHEMA``, docs/csv.md). convention: "lab" (the centre's velocities) or "paper"
    (``v_tangential_mps`` is the paper's V0y even with spin; ``fitting._problem.velocity``).

    Raises ``DataError`` naming the file, the row ("row N", the header being row 1) and the column.
    """
    path = os.fspath(path)
    header, frame, rows = _table(path)
    obs_cols = [c for c in OBSERVATIONS if c in frame]
    if not obs_cols:
        _fail(
            path,
            f"row 1: no observation column; expected at least one of {', '.join(OBSERVATIONS)}",
        )
    for c in frame:
        if c.endswith(SIGMA_SUFFIX) and c[: -len(SIGMA_SUFFIX)] not in frame:
            _fail(
                path, f'row 1: column "{c}" has no observation column "{c[: -len(SIGMA_SUFFIX)]}"'
            )
    scene = scene_columns(path, frame, header, rows, convention)
    observed, sigma = {}, {}
    for col in obs_cols:
        observed[OBSERVATIONS[col]], sigma[OBSERVATIONS[col]] = _observation(path, frame, col, rows)
    if all(np.all(np.isnan(v)) for v in observed.values()):
        _fail(path, "no observed value in any row")
    _check_defined(path, observed, scene, rows)
    if PAIR_RADIUS in header and "spin_exit" in observed:
        _fail(
            path,
            'row 1: column "spin_exit_radps" with two spheres: their exit spins are two numbers; '
            "give beta (the contact points' tangential restitution) instead (docs/csv.md)",
        )
    group = np.char.strip(frame["group"]) if "group" in frame else None
    return Impacts(
        scene["radius"],
        scene["mass"],
        scene["v_normal"],
        scene["v_tangential"],
        scene["spin"],
        observed,
        sigma,
        source=path,
        group=group,
        csv_rows=rows,
    )
