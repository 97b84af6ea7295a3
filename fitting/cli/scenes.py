"""Scene CSVs for `viscoimpact simulate` / `sensitivity`, read in chunks and validated vectorially,
and material specifications (NAME=VALUE lists or a fit's JSON)."""

from __future__ import annotations

import json
import os

import numpy as np

import viscoimpact_jax as vi

from .._problem.arguments import UsageError, parse_assignments
from .._problem.csv import DataError, Rows
from .._problem.data import check_header, scene_columns
from .._rate.params import MODELS
from .._rate.result import model_from_json

MATERIAL_NAMES = ("E_storage", "E_loss", "G_storage", "G_loss", "k_p", "k_h", "friction")


def iter_scenes(path, chunk_rows: int = 100_000, convention: str = "lab"):
    """Yield (line numbers, arrays) per chunk of at most ``chunk_rows`` rows: arrays radius, mass,
    v_normal, v_tangential, spin [SI], validated; each row's line number as a spreadsheet shows it
    (header = row 1). Through the one reader (``fitting._problem.csv``): memory is bounded by the
    chunk. DataError with row and column. convention: as ``fitting.load_impacts``."""
    path = os.fspath(path)
    with Rows(path) as table:
        if table.header is None:
            raise DataError(
                f"{path}: the file is empty (expected a header row and at least one data row)"
            )
        check_header(path, table.header, table.header_line)
        any_rows = False
        for lines, frame in table.chunks(chunk_rows):
            any_rows = True
            yield lines, scene_columns(path, frame, table.header, lines, convention)
    if not any_rows:
        raise DataError(f"{path}: no data rows (only a header)")


EMPTY = ("radius", "mass", "v_normal", "v_tangential", "spin")


def iter_scene_share(path, chunk_rows: int, processes, convention: str = "lab"):
    """``iter_scenes`` for process ``processes.index`` of ``processes.count``: one item per chunk of
    the CSV, (the chunk's line numbers of this process's part, that part: ``Processes.share``; empty
    past the end). Each process reads every row (csv decides where rows end) but converts only its
    own. Every process yields the same number of items, which keeps the processes' collective steps
    in step."""
    total, per_process = processes.share(chunk_rows)
    lo, hi = processes.index * per_process, (processes.index + 1) * per_process
    path = os.fspath(path)
    with Rows(path) as table:
        if table.header is None:
            raise DataError(
                f"{path}: the file is empty (expected a header row and at least one data row)"
            )
        check_header(path, table.header, table.header_line)
        any_rows = False
        for lines, frame in table.chunks(total):
            any_rows = True
            part = {k: v[lo:hi] for k, v in frame.items()}
            if not part[table.header[0]].size:
                yield lines[lo:hi], {k: np.zeros(0) for k in EMPTY}
                continue
            yield lines[lo:hi], scene_columns(path, part, table.header, lines[lo:hi], convention)
    if not any_rows:
        raise DataError(f"{path}: no data rows (only a header)")


def _is_file(spec: str) -> bool:
    return spec.endswith(".json") or os.path.isfile(spec)


MAX_JSON_BYTES = 16 << 20  # a fit's JSON is a few kB


def _unique(pairs) -> dict:
    """json's object hook: a key given twice is an error, not the last value."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f'the key "{k}" is given twice')
        out[k] = v
    return out


def _no_constant(name):
    raise ValueError(f"{name} is not a JSON number (strict JSON has no NaN or Infinity)")


def read_json(spec: str, option: str = "--material") -> dict:
    """A JSON object from the file ``spec``, strictly: no duplicate keys, no NaN or Infinity, a
    depth Python can parse, an object at the top. UsageError naming the option and the file
    otherwise."""
    try:
        if os.path.getsize(spec) > MAX_JSON_BYTES:
            raise UsageError(
                f"{option} {spec}: larger than {MAX_JSON_BYTES >> 20} MiB: not a fit's JSON"
            )
        with open(spec, encoding="utf-8") as f:
            data = json.loads(f.read(), object_pairs_hook=_unique, parse_constant=_no_constant)
    except OSError as e:
        raise UsageError(f"{option} {spec}: cannot read: {e.strerror}") from None
    except RecursionError:
        raise UsageError(f"{option} {spec}: cannot read JSON: nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise UsageError(f"{option} {spec}: cannot read JSON: {e}") from None
    if not isinstance(data, dict):
        raise UsageError(
            f"{option} {spec}: expected a JSON object (a fit's JSON), got a {type(data).__name__}"
        )
    return data


def _number(spec, name, value, *, allow_none=False) -> float | None:
    """A parameter of a JSON as a float: a JSON number (not a bool, string, list or object), finite;
    None where ``allow_none`` and it is null."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UsageError(f"--material {spec}: {name} = {json.dumps(value)[:60]} is not a number")
    if not np.isfinite(value):
        raise UsageError(f"--material {spec}: {name} = {value} is not finite")
    return float(value)


def _fit_method(spec: str, entry):
    """The method a fit JSON names ("method": {"name", "options"}), built with its options; None
    without one."""

    if entry is None:
        return None
    if not isinstance(entry, dict) or not isinstance(entry.get("options", {}), dict):
        raise UsageError(f'--material {spec}: "method" must be an object with a name and options')
    cls = {"ClosedForm": vi.ClosedForm, "Similarity": vi.Similarity, "Numerical": vi.Numerical}.get(
        entry.get("name")
    )
    if cls is None:
        raise UsageError(f"--material {spec}: unknown method {entry.get('name')!r}")
    try:
        return cls(**entry.get("options", {}))
    except (TypeError, ValueError) as e:
        raise UsageError(f"--material {spec}: method options: {e}") from None


def _rate_model(spec: str, data: dict):
    """The model of a rate-model fit JSON (one with "material_model" other than "constant"), its
    parameters checked (``check_rate_parameters``)."""
    if data.get("material_model") not in MODELS:
        raise UsageError(
            f"--material {spec}: unknown material_model {data.get('material_model')!r}; one of "
            f"{', '.join(MODELS)}"
        )
    params = data.get("parameters")
    if not isinstance(params, dict):
        raise UsageError(f'--material {spec}: "parameters" must be an object')
    tie = data.get("tie_poisson")
    if tie is not None and not (-1.0 < _number(spec, "tie_poisson", tie) <= 0.5):
        raise UsageError(f"--material {spec}: tie_poisson = {tie} must lie in (-1, 0.5]")
    check_rate_parameters(spec, params)
    try:
        return model_from_json(data)
    except (KeyError, TypeError, ValueError) as e:
        raise UsageError(f"--material {spec}: not a readable rate-model fit: {e}") from None


def check_rate_parameters(spec: str, params: dict) -> None:
    """UsageError for a rate model's parameter outside its model's range: moduli, viscosities,
    relaxation times and weights > 0 (k_h, friction >= 0), an unrelaxed modulus at least the relaxed
    one, a fractional order in (0, 1)."""
    for name, value in params.items():
        values = value if isinstance(value, list) else [value]
        for x in values:
            v = _number(spec, f"parameters.{name}", x, allow_none=name == "friction")
            if v is None:
                continue
            ok, bound = (
                ((0 < v < 1), "in (0, 1)")
                if name.startswith("alpha_")
                else ((v >= 0, ">= 0") if name in ("k_h", "friction") else (v > 0, "> 0"))
            )
            if not ok:
                raise UsageError(f"--material {spec}: parameters.{name} = {v:g} must be {bound}")
    for pair in ("E", "G"):
        lo, hi = params.get(f"{pair}_relaxed"), params.get(f"{pair}_unrelaxed")
        if isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and hi < lo:
            raise UsageError(
                f"--material {spec}: parameters.{pair}_unrelaxed = {hi:g} must be at least "
                f"{pair}_relaxed = {lo:g}"
            )


def parse_material(spec: str):
    """The material of --material, and the method its fit JSON names (None for NAME=VALUE lists and
    JSON without one): a ``Material`` from
    "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414[,k_h=1] [,friction=0.1]" or
    from the JSON written by `viscoimpact fit --json` (its "parameters", k_h included, friction null
    for inf: no slip); the rate model of the JSON of `viscoimpact fit --material-model ...`. The
    JSON is read strictly (``read_json``), each parameter a finite number; the domain is checked by
    the caller."""

    method = None
    if _is_file(spec):
        data = read_json(spec)
        method = _fit_method(spec, data.get("method"))
        if data.get("material_model", "constant") != "constant":
            return _rate_model(spec, data), method
        raw = data.get("parameters", data)
        if not isinstance(raw, dict):
            raise UsageError(f'--material {spec}: "parameters" must be an object')
        params = {
            k: _number(spec, f"parameters.{k}", v, allow_none=k == "friction")
            for k, v in raw.items()
            if k in MATERIAL_NAMES or "parameters" not in data
        }
    else:
        params = parse_assignments(
            spec.split(","), "--material", "NAME=VALUE,... or a fit JSON file"
        )
    unknown = set(params) - set(MATERIAL_NAMES)
    missing = [n for n in MATERIAL_NAMES[:5] if n not in params]
    if unknown:
        raise UsageError(
            f"--material: unknown parameter(s) {sorted(unknown)}; use {', '.join(MATERIAL_NAMES)}"
        )
    if missing:
        raise UsageError(f"--material: missing {', '.join(missing)}")
    params = {
        k: v
        for k, v in params.items()
        if not (k == "friction" and (v is None or float(v) == float("inf")))
    }
    # no friction: None, no slip
    return vi.Material(**{k: float(v) for k, v in params.items()}), method
