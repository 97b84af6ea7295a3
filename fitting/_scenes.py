"""Scene CSVs for `viscoimpact simulate` / `sensitivity`, read in chunks and validated vectorially, and
material specifications (NAME=VALUE lists or a fit's JSON)."""

from __future__ import annotations

import csv
import io
import json
import math
import os

import numpy as np
import pandas as pd

from ._data import DataError

MATERIAL_NAMES = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h")


def _sniff(path):
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    text = head.decode("utf-8-sig", errors="replace")
    if not text.strip():
        raise DataError(f"{path}: the file is empty (expected a header row and at least one data row)")
    first = text.splitlines()[0]
    delimiter = ";" if first.count(";") > first.count(",") else ","
    header = [h.strip() for h in next(csv.reader(io.StringIO(first), delimiter=delimiter))]
    seen = {}
    for i, h in enumerate(header):
        if h in seen:
            raise DataError(f'{path}: row 1: duplicated column "{h}" (columns {seen[h] + 1} and {i + 1})')
        seen[h] = i
    from ._data import KNOWN_COLUMNS, warn_unknown_columns

    warn_unknown_columns(path, header, KNOWN_COLUMNS)
    missing = [c for c in ("radius_m", "v_normal_mps") if c not in header]
    if "mass_kg" not in header and "density_kgm3" not in header:
        missing.append("mass_kg or density_kgm3")
    if missing:
        raise DataError(f"{path}: row 1: missing required column(s): {', '.join(missing)}")
    return delimiter, header


def _column(path, frame, col, first_row, *, required, positive):
    cells = frame[col].astype(str).str.strip()
    values = pd.to_numeric(cells, errors="coerce").to_numpy(dtype=np.float64)
    empty = (cells == "").to_numpy()
    checks = [
        (required & empty, lambda i: "empty cell (a value is required)"),
        (~empty & np.isnan(values) & ~cells.str.lower().isin(["nan", "inf", "-inf", "+inf"]).to_numpy(),
         lambda i: f'"{cells.iloc[i]}" is not a number'),
        (~empty & ~np.isfinite(values), lambda i: f"{cells.iloc[i]} is not finite"),
    ]
    if positive:
        checks.append((np.isfinite(values) & ~(values > 0), lambda i: f"{values[i]:g} must be > 0"))
    for bad, message in checks:
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f'{path}: row {first_row + i}, column "{col}": {message(i)}')
    return np.where(empty, 0.0, values)


def iter_scenes(path, chunk_rows: int = 100_000):
    """Yield (first_row, arrays) per chunk: arrays radius, mass, v_normal, v_tangential, spin [SI].

    Rows are numbered as a spreadsheet shows them (header = row 1). Raises DataError with row and column."""
    path = os.fspath(path)
    delimiter, header = _sniff(path)
    first_row, any_rows = 2, False
    reader = pd.read_csv(path, sep=delimiter, dtype=str, keep_default_na=False, skipinitialspace=True,
                         chunksize=chunk_rows, encoding="utf-8-sig")
    for frame in reader:
        frame.columns = header
        any_rows = True
        col = lambda c, **kw: _column(path, frame, c, first_row, **kw)  # noqa: E731
        radius = col("radius_m", required=True, positive=True)
        if "mass_kg" in header:
            mass = col("mass_kg", required=True, positive=True)
        else:
            mass = 4.0 / 3.0 * math.pi * radius**3 * col("density_kgm3", required=True, positive=True)
        arrays = dict(radius=radius, mass=mass, v_normal=col("v_normal_mps", required=True, positive=True))
        n = len(frame)
        arrays["v_tangential"] = (col("v_tangential_mps", required=True, positive=False)
                                  if "v_tangential_mps" in header else np.zeros(n))
        arrays["spin"] = col("spin_radps", required=True, positive=False) if "spin_radps" in header else np.zeros(n)
        yield first_row, arrays
        first_row += n
    if not any_rows:
        raise DataError(f"{path}: no data rows (only a header)")


def _is_file(spec: str) -> bool:
    return spec.endswith(".json") or os.path.isfile(spec)


def _read_json(spec: str) -> dict:
    from ._cli_common import UsageError

    try:
        with open(spec, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"--material {spec}: cannot read JSON: {e}") from None


def material_method(spec: str):
    """The method a fit JSON names ("method": {"name", "options"}), built with its options; None otherwise."""
    from ._cli_common import UsageError

    import viscoimpact_jax as vi

    if not _is_file(spec):
        return None
    entry = _read_json(spec).get("method")
    if not isinstance(entry, dict):
        return None
    cls = {"ClosedForm": vi.ClosedForm, "Similarity": vi.Similarity, "Numerical": vi.Numerical}.get(entry.get("name"))
    if cls is None:
        raise UsageError(f"--material {spec}: unknown method {entry.get('name')!r}")
    try:
        return cls(**entry.get("options", {}))
    except (TypeError, ValueError) as e:
        raise UsageError(f"--material {spec}: method options: {e}") from None


def parse_material(spec: str) -> dict:
    """A material from "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414[,k_h=1]" or from
    the JSON written by `viscoimpact fit --json` (its "parameters", k_h included)."""
    from ._cli_common import UsageError

    if _is_file(spec):
        data = _read_json(spec)
        params = data.get("parameters", data)
    else:
        from ._cli_common import parse_assignments

        params = parse_assignments(spec.split(","), "--material", "NAME=VALUE,... or a fit JSON file")
    unknown = set(params) - set(MATERIAL_NAMES)
    missing = [n for n in MATERIAL_NAMES[:5] if n not in params]
    if unknown:
        raise UsageError(f"--material: unknown parameter(s) {sorted(unknown)}; use {', '.join(MATERIAL_NAMES)}")
    if missing:
        raise UsageError(f"--material: missing {', '.join(missing)}")
    return {k: float(v) for k, v in params.items()}
