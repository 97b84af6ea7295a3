"""Scene CSVs for `viscoimpact simulate` / `sensitivity`, read in chunks and validated vectorially, and
material specifications (NAME=VALUE lists or a fit's JSON)."""

from __future__ import annotations

import json
import os

import numpy as np

from ._csv import DataError, Rows
from ._data import check_header, scene_columns

MATERIAL_NAMES = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h", "friction")


def iter_scenes(path, chunk_rows: int = 100_000):
    """Yield (line numbers, arrays) per chunk of at most ``chunk_rows`` rows: arrays radius, mass, v_normal,
    v_tangential, spin [SI], validated; each row's line number as a spreadsheet shows it (header = row 1).
    Through the one reader (``fitting._csv``): memory is bounded by the chunk. DataError with row and column."""
    path = os.fspath(path)
    with Rows(path) as table:
        if table.header is None:
            raise DataError(f"{path}: the file is empty (expected a header row and at least one data row)")
        check_header(path, table.header, table.header_line)
        any_rows = False
        for lines, frame in table.chunks(chunk_rows):
            any_rows = True
            yield lines, scene_columns(path, frame, table.header, lines)
    if not any_rows:
        raise DataError(f"{path}: no data rows (only a header)")


EMPTY = ("radius", "mass", "v_normal", "v_tangential", "spin")


def iter_scene_share(path, chunk_rows: int, processes):
    """``iter_scenes`` for process ``processes.index`` of ``processes.count``: one item per chunk of the CSV,
    (the chunk's line numbers of this process's part, that part: ``Processes.share``; empty past the end). Each
    process reads every row (csv decides where rows end) but converts only its own. Every process yields the
    same number of items, which keeps the processes' collective steps in step."""
    total, per_process = processes.share(chunk_rows)
    lo, hi = processes.index * per_process, (processes.index + 1) * per_process
    path = os.fspath(path)
    with Rows(path) as table:
        if table.header is None:
            raise DataError(f"{path}: the file is empty (expected a header row and at least one data row)")
        check_header(path, table.header, table.header_line)
        any_rows = False
        for lines, frame in table.chunks(total):
            any_rows = True
            part = {k: v[lo:hi] for k, v in frame.items()}
            if not part[table.header[0]].size:
                yield lines[lo:hi], {k: np.zeros(0) for k in EMPTY}
                continue
            yield lines[lo:hi], scene_columns(path, part, table.header, lines[lo:hi])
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
