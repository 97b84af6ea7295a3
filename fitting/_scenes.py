"""Scene CSVs for `viscoimpact simulate` / `sensitivity`, read in chunks and validated vectorially, and
material specifications (NAME=VALUE lists or a fit's JSON)."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pandas as pd

from ._data import DataError, read_header, scene_columns

MATERIAL_NAMES = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h", "friction")


def _sniff(path):
    """The delimiter and header of a scenes CSV, from its first 64 KiB (``_data.read_header``)."""
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    text = head.decode("utf-8-sig", errors="replace")
    if not text.strip():
        raise DataError(f"{path}: the file is empty (expected a header row and at least one data row)")
    return read_header(path, text.splitlines()[0])


def iter_scenes(path, chunk_rows: int = 100_000):
    """Yield (first_row, arrays) per chunk: arrays radius, mass, v_normal, v_tangential, spin [SI].

    Rows are numbered as a spreadsheet shows them (header = row 1). Raises DataError with row and column."""
    path = os.fspath(path)
    delimiter, header = _sniff(path)
    first_row, any_rows = 2, False
    for frame in _reader(path, delimiter, chunk_rows):
        frame.columns = header
        any_rows = True
        yield first_row, scene_columns(path, frame, header, first_row)
        first_row += len(frame)
    if not any_rows:
        raise DataError(f"{path}: no data rows (only a header)")


def _reader(path, delimiter, chunksize, skiprows=None):
    """pandas' chunked reader of a scenes CSV, every cell a string (validated by ``scene_columns``); a row with
    more cells than the header raises DataError naming it."""
    reader = pd.read_csv(path, sep=delimiter, dtype=str, keep_default_na=False, skipinitialspace=True,
                         chunksize=chunksize, encoding="utf-8-sig", skiprows=skiprows)
    try:
        yield from reader
    except pd.errors.ParserError as e:
        found = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(e))
        if found is None:
            raise DataError(f"{path}: not a CSV table: {e}") from None
        n, line, saw = found.groups()
        raise DataError(f"{path}: row {line}: {saw} cells, but the header has {n} columns") from None


def iter_scene_share(path, chunk_rows: int, processes, n_rows: int):
    """``iter_scenes`` for process ``processes.index`` of ``processes.count``: one item per chunk of the CSV,
    (the chunk's first row, this process's consecutive part of it: ``Processes.share``; empty past the end).
    Only these rows are parsed; the skipped lines are only scanned for their ends. Every process yields the
    same number of items, which keeps the processes' collective steps in step."""
    path = os.fspath(path)
    delimiter, header = _sniff(path)
    if n_rows <= 0:
        raise DataError(f"{path}: no data rows (only a header)")
    total, per_process = processes.share(chunk_rows)
    p = processes.index

    def skip(line):
        return line > 0 and ((line - 1) % total) // per_process != p

    reader = _reader(path, delimiter, per_process, skiprows=skip)
    empty = {k: np.zeros(0) for k in ("radius", "mass", "v_normal", "v_tangential", "spin")}
    for k in range(-(-n_rows // total)):
        chunk_first = 2 + k * total
        frame = next(reader, None)
        if frame is None:
            yield chunk_first, empty
            continue
        frame.columns = header
        yield chunk_first, scene_columns(path, frame, header, chunk_first + p * per_process)


def _is_file(spec: str) -> bool:
    return spec.endswith(".json") or os.path.isfile(spec)


def _read_json(spec: str) -> dict:
    from ._cli_common import UsageError

    try:
        with open(spec, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"--material {spec}: cannot read JSON: {e}") from None


def _fit_method(spec: str, entry):
    """The method a fit JSON names ("method": {"name", "options"}), built with its options; None without one."""
    from ._cli_common import UsageError

    import viscoimpact_jax as vi

    if not isinstance(entry, dict):
        return None
    cls = {"ClosedForm": vi.ClosedForm, "Similarity": vi.Similarity, "Numerical": vi.Numerical}.get(entry.get("name"))
    if cls is None:
        raise UsageError(f"--material {spec}: unknown method {entry.get('name')!r}")
    try:
        return cls(**entry.get("options", {}))
    except (TypeError, ValueError) as e:
        raise UsageError(f"--material {spec}: method options: {e}") from None


def _rate_model(spec: str, data: dict):
    """The model of a rate-model fit JSON (one with "material_model" other than "constant")."""
    from ._cli_common import UsageError
    from ._rate_fit import model_from_json

    try:
        return model_from_json(data)
    except (KeyError, TypeError, ValueError) as e:
        raise UsageError(f"--material {spec}: not a readable rate-model fit: {e}") from None


def parse_material(spec: str):
    """The material of --material, and the method its fit JSON names (None for NAME=VALUE lists and JSON
    without one): a ``Material`` from "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414[,k_h=1]
    [,friction=0.1]" or from the JSON written by `viscoimpact fit --json` (its "parameters", k_h included,
    friction null for inf: no slip); the rate model of
    the JSON of `viscoimpact fit --material-model ...`. The JSON is read once."""
    import viscoimpact_jax as vi

    from ._cli_common import UsageError

    method = None
    if _is_file(spec):
        data = _read_json(spec)
        method = _fit_method(spec, data.get("method"))
        if data.get("material_model", "constant") != "constant":
            return _rate_model(spec, data), method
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
    params = {k: v for k, v in params.items() if not (k == "friction" and (v is None or float(v) == float("inf")))}
    return vi.Material(**{k: float(v) for k, v in params.items()}), method  # no friction: None, no slip
