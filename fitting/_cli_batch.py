"""`viscoimpact simulate` (streamed batch forward runs) and `viscoimpact sensitivity`."""

from __future__ import annotations

import os
import sys


def _outputs(text):
    from .cli import UsageError
    from viscoimpact_jax._sensitivity import check_outputs

    try:
        return check_outputs([o.strip() for o in text.split(",") if o.strip()])
    except ValueError as e:
        raise UsageError(str(e)) from None


def _progress_bar(done, total, start):
    import time

    frac = done / max(total, 1)
    bar = "#" * int(30 * frac)
    rate = done / max(time.perf_counter() - start, 1e-9)
    print(f"\r  [{bar:<30}] {done:,} scenes  {rate:,.0f}/s", end="", file=sys.stderr, flush=True)


def cmd_simulate(args) -> int:
    import time

    import numpy as np

    import viscoimpact_jax as vi
    from viscoimpact_jax._io import atomic_path

    from ._scenes import iter_scenes, parse_material
    from .cli import EXIT_OK, UsageError, _method

    if os.path.abspath(args.out) == os.path.abspath(args.csv):
        raise UsageError(f"refusing to overwrite the input file {args.csv}")
    material = vi.Material(**parse_material(args.material))
    outputs = _outputs(args.outputs)
    method = _method(args.method)
    start, total = time.perf_counter(), 0
    columns = ["radius_m", "mass_kg", "v_normal_mps", "v_tangential_mps", "spin_radps", *outputs, "valid", "status"]
    with atomic_path(args.out) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(",".join(columns) + "\n")
            for first_row, a in iter_scenes(args.csv, args.chunk_rows):
                scene = vi.Scene(a["radius"], a["mass"], a["v_normal"], a["v_tangential"], a["spin"])
                r = vi.simulate_batch(material, scene, outputs=outputs, method=method, chunk_size=args.chunk_size)
                block = np.column_stack([a["radius"], a["mass"], a["v_normal"], a["v_tangential"], a["spin"],
                                         *(r[o] for o in outputs), r["valid"].astype(int), r["status"]])
                fmt = ["%.17g"] * (5 + len(outputs)) + ["%d", "%d"]
                np.savetxt(f, block, delimiter=",", fmt=fmt)
                total += len(a["radius"])
                if not args.quiet:
                    _progress_bar(total, total, start)
    if not args.quiet:
        print(file=sys.stderr)
    print(f"wrote {args.out}: {total:,} scenes, outputs {', '.join(outputs)} ({time.perf_counter() - start:.1f} s)")
    return EXIT_OK


def cmd_sensitivity(args) -> int:
    import numpy as np

    import viscoimpact_jax as vi
    from viscoimpact_jax._io import atomic_write_json

    from ._scenes import iter_scenes, parse_material
    from .cli import EXIT_OK, UsageError, _method

    material = vi.Material(**parse_material(args.material))
    outputs = _outputs(args.outputs)
    if args.scenes:
        parts = [a for _, a in iter_scenes(args.scenes)]
        cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        scene = vi.Scene(cat["radius"], cat["mass"], cat["v_normal"], cat["v_tangential"], cat["spin"])
    else:
        if args.radius is None or args.v_normal is None or (args.mass is None and args.density is None):
            raise UsageError("give --scenes FILE.csv, or --radius, --mass (or --density) and --v-normal")
        if args.mass is not None:
            scene = vi.Scene(args.radius, args.mass, args.v_normal, args.v_tangential, args.spin)
        else:
            scene = vi.Scene.sphere(args.radius, args.density, args.v_normal, args.v_tangential, args.spin)
    s = vi.sensitivity(material, scene, outputs=outputs, method=_method(args.method), relative=not args.absolute)
    frame = s.to_frame()
    kind = "elasticities d ln(output) / d ln(parameter)" if s.relative else "derivatives d output / d parameter [SI]"
    print(f"sensitivity ({kind}; {args.method}):")
    with __import__("pandas").option_context("display.width", 200, "display.max_columns", 20):
        print(frame.T.to_string(float_format=lambda v: f"{v + 0.0:.6g}"))  # + 0.0: no "-0"
    if not np.all(s.valid):
        print(f"warning: {int((~s.valid).sum())} scene(s) outside the validity domain (derivatives 0)")
    if args.json:
        data = {"relative": s.relative, "method": args.method, "outputs": list(outputs),
                "parameters": list(s.parameters), "valid": np.asarray(s.valid).reshape(-1).tolist(),
                "values": {o: np.asarray(s.values[o]).reshape(-1).tolist() for o in outputs},
                "sensitivities": {o: {p: [None if not np.isfinite(v) else float(v)
                                          for v in np.asarray(s.derivatives[o][p]).reshape(-1)]
                                      for p in s.parameters} for o in outputs}}
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    return EXIT_OK


MATERIAL_HELP = ('E_storage=..,E_loss=..,G_storage=..,G_loss=..,k_p=..[,k_h=..] in Pa and -, or the JSON written '
                 'by `viscoimpact fit --json`')


def register(sub) -> None:
    p = sub.add_parser("simulate", help="batch forward runs over a CSV of scenes, streamed in chunks")
    p.add_argument("csv", help="scenes CSV: radius_m, mass_kg or density_kgm3, v_normal_mps[, v_tangential_mps, spin_radps]")
    p.add_argument("--material", required=True, help=MATERIAL_HELP)
    p.add_argument("--out", required=True, help="results CSV (written atomically)")
    p.add_argument("--outputs", default="restitution,contact_time,v_tangential_exit", help="comma-separated Rebound fields")
    p.add_argument("--method", default="closed-form", help="closed-form (default) or numerical")
    p.add_argument("--chunk-rows", type=int, default=200_000, help="CSV rows read per chunk (default 200000)")
    p.add_argument("--chunk-size", type=int, default=None, help="scenes per device batch (default 131072)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    q = sub.add_parser("sensitivity", help="d output / d parameter (elasticities) for one scene or a CSV of scenes")
    q.add_argument("--material", required=True, help=MATERIAL_HELP)
    q.add_argument("--scenes", metavar="CSV", help="scenes CSV (as for simulate)")
    q.add_argument("--radius", type=float, help="[m]")
    q.add_argument("--mass", type=float, help="[kg]")
    q.add_argument("--density", type=float, help="[kg/m^3] (instead of --mass)")
    q.add_argument("--v-normal", type=float, help="[m/s]")
    q.add_argument("--v-tangential", type=float, default=0.0, help="[m/s] (default 0)")
    q.add_argument("--spin", type=float, default=0.0, help="[rad/s] (default 0)")
    q.add_argument("--outputs", default="restitution,contact_time,v_tangential_exit", help="comma-separated Rebound fields")
    q.add_argument("--method", default="closed-form", help="closed-form (default) or numerical")
    q.add_argument("--absolute", action="store_true", help="plain derivatives instead of elasticities")
    q.add_argument("--json", metavar="FILE", help="write the table as JSON")
    q.set_defaults(func=cmd_sensitivity)
