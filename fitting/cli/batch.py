"""`viscoimpact simulate` (streamed batch forward runs) and `viscoimpact sensitivity`."""

from __future__ import annotations

import contextlib
import sys
import time

import jax
import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax import _distributed, _domain
from viscoimpact_jax._io import atomic_file, atomic_write_json
from viscoimpact_jax._observables import LAB_OBSERVABLES, lab_defined, lab_observable
from viscoimpact_jax._sensitivity import check_outputs

from .._problem.csv import count_rows
from .._problem.loss import base_fields
from . import processes as _cli_processes
from .common import EXIT_INADEQUATE, EXIT_OK, UsageError, add_convention_argument, method_from_name
from .scenes import iter_scene_share, iter_scenes, parse_material


def _outputs(text, lab=False):
    """The --outputs names, checked: Rebound fields, and with ``lab`` the lab observables too
    (``viscoimpact_jax._observables``)."""
    names = [o.strip() for o in text.split(",") if o.strip()]
    try:
        if lab and any(o in LAB_OBSERVABLES for o in names):
            rest = [o for o in names if o not in LAB_OBSERVABLES]
            check_outputs(rest or ["restitution"])
            return tuple(names)
        return check_outputs(names)
    except ValueError as e:
        also = f" (or the lab observables {', '.join(LAB_OBSERVABLES)})" if lab else ""
        raise UsageError(f"{e}{also}") from None


def _lab_values(a, outputs) -> dict:
    """Each lab observable of ``outputs`` as (values, defined), from ``a``: the rows' scene columns
    and the Rebound fields they are made of."""
    scene = (a["radius"], a["v_normal"], a["v_tangential"], a["spin"])
    return {
        o: (
            lab_observable(o, a, *scene, xp=np),
            lab_defined(o, a["radius"], a["v_tangential"], a["spin"], xp=np),
        )
        for o in outputs
        if o in LAB_OBSERVABLES
    }


def _write_block(f, rows, outputs, defined) -> None:
    """The rows as CSV lines: %.17g numbers, an empty cell where a lab observable is undefined
    (``defined``: lab observable -> where it is defined)."""
    columns = [*(rows[c] for c in SCENE_COLUMNS), *(rows[o] for o in outputs)]
    if not defined:
        block = np.column_stack([*columns, rows["valid"].astype(int), rows["status"]])
        np.savetxt(f, block, delimiter=",", fmt=["%.17g"] * len(columns) + ["%d", "%d"])
        return
    cells = [np.char.mod("%.17g", np.asarray(c, float)) for c in columns]
    for k, o in enumerate(outputs):
        if o in defined:
            j = len(SCENE_COLUMNS) + k
            cells[j] = np.where(defined[o], cells[j], "")
    cells += [np.char.mod("%d", rows["valid"].astype(int)), np.char.mod("%d", rows["status"])]
    f.write("".join(",".join(r) + "\n" for r in zip(*cells)))


def _progress_bar(done, total, start):

    frac = min(done / max(total, 1), 1.0)
    bar = "#" * int(30 * frac)
    rate = done / max(time.perf_counter() - start, 1e-9)
    print(
        f"\r  [{bar:<30}] {frac:4.0%} {done:,} of {total:,} scenes  {rate:,.0f}/s",
        end="",
        file=sys.stderr,
        flush=True,
    )


def material_and_method(args):
    """The --material (a ``Material``, or a rate model from a rate-model fit JSON) and the method:
    --method when given; else the method of the fit JSON given as --material; else the closed form.
    DomainError (exit 2) naming the parameter and its bound when a constant material lies outside
    the model's domain (a batch would otherwise give filler values for every row)."""

    material, fit_method = parse_material(args.material)
    if not material.rate_dependent:
        # any valid scene: only the material's own bounds are checked here
        scene = vi.Scene(0.01, 0.01, 1.0)
        _domain.raise_for_status(
            material, scene, np.asarray(_domain.input_status(material, scene)), np.nan
        )
    method = method_from_name(args.method) if args.method else fit_method or vi.ClosedForm()
    return material, method


class _InvalidRows:
    """Counts invalid scenes by status and keeps the first few CSV row numbers."""

    KEEP = 10

    def __init__(self):
        self.count, self.rows, self.by_status = 0, [], {}

    def add(self, lines, status):
        """The chunk's rows: their line numbers and Status codes."""

        bad = np.flatnonzero(status != 0)
        self.count += bad.size
        self.rows += [int(lines[i]) for i in bad[: max(self.KEEP - len(self.rows), 0)]]
        for code in np.unique(status[bad]):
            name = vi.Status(int(code)).name
            self.by_status[name] = self.by_status.get(name, 0) + int(np.sum(status[bad] == code))

    def text(self, total) -> str:
        kinds = ", ".join(f"{k}: {v:,}" for k, v in sorted(self.by_status.items()))
        more = ", ..." if self.count > len(self.rows) else ""
        return (
            f"{self.count:,} of {total:,} scenes are invalid ({kinds}; rows "
            f"{', '.join(map(str, self.rows))}"
            f"{more}); their outputs are filler values, flagged by the valid and status columns"
        )


def _at_impact_frequency(model, scene):

    return model.at(vi.impact_frequency(model, scene))


_per_scene_jit = jax.jit(_at_impact_frequency)


def _per_scene_material(model, scene):
    """The constant ``Material`` of each scene: ``model`` at that scene's impact frequency omega*
    (Eq. 78), one compiled program for every chunk of the same length."""
    return _per_scene_jit(model, scene)


SCENE_COLUMNS = ("radius", "mass", "v_normal", "v_tangential", "spin")


def cmd_simulate(args) -> int:

    for name in ("chunk_rows", "chunk_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    outputs = _outputs(args.outputs, lab=True)
    processes = _cli_processes.start(args)  # before any JAX computation
    material, method = material_and_method(args)

    start, expected = time.perf_counter(), count_rows(args.csv)
    invalid = _InvalidRows()
    writer = processes.index == 0
    try:
        # process 0 writes every row
        with atomic_file(args.out) if writer else contextlib.nullcontext() as f:
            total = _simulate_rows(
                args, processes, material, method, outputs, f, invalid, start, expected
            )
    except Exception as e:
        lost = _cli_processes.lost_process(e, processes)
        if lost is None:
            raise
        raise lost from None
    if not writer:
        return EXIT_OK
    if not args.quiet:
        print(file=sys.stderr)
    where = f" by {processes.count} processes" if processes.count > 1 else ""
    print(
        f"wrote {args.out}: {total:,} scenes, outputs {', '.join(outputs)}, "
        f"{type(method).__name__}{where} "
        f"({time.perf_counter() - start:.1f} s)"
    )
    if invalid.count:
        print(f"{'error' if args.strict else 'warning'}: {invalid.text(total)}", file=sys.stderr)
        if args.strict:
            return EXIT_INADEQUATE
    return EXIT_OK


def _simulate_rows(args, processes, material, method, outputs, f, invalid, start, expected) -> int:
    """Stream the CSV's rows through ``simulate_batch`` and (process 0) into the open output ``f``;
    the row count. Several processes: each simulates its part of every chunk, and process 0 gathers
    the chunk in row order."""

    columns = ["radius_m", "mass_kg", "v_normal_mps", "v_tangential_center_mps", "spin_radps"]
    if f is not None:
        f.write(",".join([*columns, *outputs, "valid", "status"]) + "\n")
    several = processes.count > 1
    chunks = (
        iter_scene_share(args.csv, args.chunk_rows, processes, args.convention)
        if several
        else iter_scenes(args.csv, args.chunk_rows, args.convention)
    )
    total = 0
    for lines, a in chunks:
        scene = vi.Scene(*(a[c] for c in SCENE_COLUMNS))
        at = _per_scene_material(material, scene) if material.rate_dependent else material
        r = vi.simulate_batch(
            at,
            scene,
            outputs=base_fields(outputs),
            method=method,
            chunk_size=args.chunk_size,
            process_local=several,
        )
        rows = {
            **{c: a[c] for c in SCENE_COLUMNS},
            **{k: r[k] for k in (*base_fields(outputs), "valid", "status")},
        }
        if several:
            rows = _distributed.gather_rows({**rows, "line": lines.astype(np.int64)})
        total += rows["radius"].size
        if f is None:
            continue
        lab = _lab_values(rows, outputs)
        values = {o: v for o, (v, _) in lab.items()}
        _write_block(f, {**rows, **values}, outputs, {o: d for o, (_, d) in lab.items()})
        invalid.add(rows.get("line", lines), np.asarray(rows["status"]))
        if not args.quiet:
            _progress_bar(total, max(expected, total), start)
    return total


def cmd_sensitivity(args) -> int:

    material, method = material_and_method(args)
    if material.rate_dependent:
        raise UsageError(
            f"sensitivity takes constant moduli; {args.material} holds a {type(material).__name__} "
            "model (simulate accepts it)"
        )
    outputs = _outputs(args.outputs)
    if args.scenes:
        parts = [a for _, a in iter_scenes(args.scenes, convention=args.convention)]
        cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        scene = vi.Scene(
            cat["radius"], cat["mass"], cat["v_normal"], cat["v_tangential"], cat["spin"]
        )
    else:
        if (
            args.radius is None
            or args.v_normal is None
            or (args.mass is None and args.density is None)
        ):
            raise UsageError(
                "give --scenes FILE.csv, or --radius, --mass (or --density) and --v-normal"
            )
        v_t = args.v_tangential  # the paper's V0y under --convention paper
        v_t = v_t + args.radius * args.spin if args.convention == "paper" else v_t
        if args.mass is not None:
            scene = vi.Scene(args.radius, args.mass, args.v_normal, v_t, args.spin)
        else:
            scene = vi.Scene.sphere(args.radius, args.density, args.v_normal, v_t, args.spin)
    s = vi.sensitivity(material, scene, outputs=outputs, method=method, relative=not args.absolute)
    frame = s.to_frame()
    kind = (
        "elasticities d ln(output) / d ln(parameter)"
        if s.relative
        else "derivatives d output / d parameter [SI]"
    )
    print(f"sensitivity ({kind}; {type(method).__name__}):")
    with __import__("pandas").option_context("display.width", 200, "display.max_columns", 20):
        print(frame.T.to_string(float_format=lambda v: f"{v + 0.0:.6g}"))  # + 0.0: no "-0"
    if args.json:
        data = {
            "relative": s.relative,
            "method": type(method).__name__,
            "outputs": list(outputs),
            "parameters": list(s.parameters),
            "valid": np.asarray(s.valid).reshape(-1).tolist(),
            "values": {o: np.asarray(s.values[o]).reshape(-1).tolist() for o in outputs},
            "sensitivities": {
                o: {
                    p: [
                        None if not np.isfinite(v) else float(v)
                        for v in np.asarray(s.derivatives[o][p]).reshape(-1)
                    ]
                    for p in s.parameters
                }
                for o in outputs
            },
        }
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    return EXIT_OK


MATERIAL_HELP = (
    "E_storage=..,E_loss=..,G_storage=..,G_loss=..,k_p=..[,k_h=..][,friction=..] in Pa and -, or "
    "the "
    "JSON written by `viscoimpact fit --json` (friction: the Coulomb mu, default inf: no slip; a "
    "finite "
    "one needs --method numerical where rows slide)"
)


METHOD_HELP = (
    "closed-form, similarity or numerical; default: the method of the fit when --material is a fit "
    "JSON (so that its predictions are reproduced), else closed-form"
)


def register(sub) -> None:

    p = sub.add_parser(
        "simulate", help="batch forward runs over a CSV of scenes, streamed in chunks"
    )
    p.add_argument(
        "csv",
        help="scenes CSV: radius_m, mass_kg or density_kgm3, v_normal_mps[, "
        "v_tangential_center_mps, spin_radps] (or speed_mps with an angle; docs/csv.md)",
    )
    add_convention_argument(p)
    p.add_argument("--material", required=True, help=MATERIAL_HELP)
    p.add_argument("--out", required=True, help="results CSV (written atomically)")
    p.add_argument(
        "--outputs",
        default="restitution,contact_time,v_tangential_exit",
        help="comma-separated Rebound fields",
    )
    p.add_argument("--method", default=None, help=METHOD_HELP)
    p.add_argument(
        "--strict", action="store_true", help="exit 4 when any scene is invalid (default: warn)"
    )
    p.add_argument(
        "--chunk-rows", type=int, default=200_000, help="CSV rows read per chunk (default 200000)"
    )
    p.add_argument(
        "--chunk-size", type=int, default=None, help="scenes per device batch (default 131072)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _cli_processes.add_arguments(p)
    p.set_defaults(func=cmd_simulate)

    q = sub.add_parser(
        "sensitivity", help="d output / d parameter (elasticities) for one scene or a CSV of scenes"
    )
    q.add_argument("--material", required=True, help=MATERIAL_HELP)
    q.add_argument("--scenes", metavar="CSV", help="scenes CSV (as for simulate)")
    q.add_argument("--radius", type=float, help="[m]")
    q.add_argument("--mass", type=float, help="[kg]")
    q.add_argument("--density", type=float, help="[kg/m^3] (instead of --mass)")
    q.add_argument("--v-normal", type=float, help="[m/s]")
    q.add_argument(
        "--v-tangential",
        type=float,
        default=0.0,
        help="the centre's tangential velocity [m/s] (default 0)",
    )
    q.add_argument("--spin", type=float, default=0.0, help="[rad/s], topspin positive (default 0)")
    add_convention_argument(q)
    q.add_argument(
        "--outputs",
        default="restitution,contact_time,v_tangential_exit",
        help="comma-separated Rebound fields",
    )
    q.add_argument("--method", default=None, help=METHOD_HELP)
    q.add_argument(
        "--absolute", action="store_true", help="plain derivatives instead of elasticities"
    )
    q.add_argument("--json", metavar="FILE", help="write the table as JSON")
    q.set_defaults(func=cmd_sensitivity)
