"""A frequency sweep from impacts, like a dynamic mechanical analyser: constant moduli fitted per
group of impacts, each group at the impact frequencies omega* its rebounds probe (Eq. 78).

Groups come from the ``group`` column or from bins of v_normal (equal numbers of rows, by
quantiles). k_p is held at the same value in every group: the value in ``fix``, or else one
estimated once from all rows (a constant-modulus fit of the pooled data), since a group alone seldom
determines it (Eq. 46).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._io import atomic_path

from .._fit import fit
from .._problem.errors import FitInputError
from .._problem.priors import MAX_DEFORMATION
from .._problem.transforms import PARAMETERS
from .fit import impact_frequencies

QUANTITIES = ("E_storage", "E_loss", "tan_E", "G_storage", "G_loss", "tan_G")


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One group: its label, rows, omega* (median, min, max) [rad/s], the moduli [Pa] and tangents
    [-] with their 1-sigma errors (NaN: not determined), the fit's verdict and status."""

    label: str
    n_rows: int
    omega: tuple
    values: dict
    std_errors: dict
    adequate: bool | None
    converged: bool

    def to_json(self) -> dict:
        def num(v):
            return None if not math.isfinite(v) else float(v)

        return {
            "label": self.label,
            "n_rows": self.n_rows,
            "omega_median": self.omega[0],
            "omega_min": self.omega[1],
            "omega_max": self.omega[2],
            "values": {k: num(v) for k, v in self.values.items()},
            "std_errors": {k: num(v) for k, v in self.std_errors.items()},
            "adequate": self.adequate,
            "converged": self.converged,
        }


@dataclasses.dataclass(frozen=True)
class Sweep:
    """``frequency_sweep``: the points (ordered by omega*), k_p and how it was set."""

    points: tuple
    k_p: float
    k_p_source: str

    def to_json(self) -> dict:
        return {
            "k_p": self.k_p,
            "k_p_source": self.k_p_source,
            "points": [p.to_json() for p in self.points],
        }


def group_labels(impacts, groups=None, bins=5) -> np.ndarray:
    """A label per row: ``groups`` when given (an array), else the ``group`` column, else the bin of
    v_normal ("v 0.5-1.2 m/s"), with ``bins`` bins of equal row counts."""
    if groups is not None:
        return np.asarray(groups).astype(str)
    if impacts.group is not None:
        return np.asarray(impacts.group).astype(str)
    v = impacts.v_normal
    if bins < 1 or bins > v.size:
        raise FitInputError(f"bins = {bins} must lie in 1..{v.size} (the number of rows)")
    order = np.argsort(v, kind="stable")
    index = np.empty(v.size, int)
    index[order] = np.arange(v.size) * bins // v.size
    labels = np.empty(v.size, object)
    for b in range(bins):
        sel = index == b
        labels[sel] = f"v {v[sel].min():.3g}-{v[sel].max():.3g} m/s"
    return labels.astype(str)


def _tangent_error(res, loss, storage) -> float:
    """1-sigma of tan = loss / storage from the fit's errors and correlation (delta method in
    logs)."""
    i, j = PARAMETERS.index(loss), PARAMETERS.index(storage)
    a, b = (
        res.std_errors[loss] / res.parameters[loss],
        res.std_errors[storage] / res.parameters[storage],
    )
    rho = res.correlation[i, j] if np.isfinite(res.correlation[i, j]) else 0.0
    var = a * a + b * b - 2 * rho * a * b
    return (
        res.parameters[loss] / res.parameters[storage] * math.sqrt(max(var, 0.0))
        if math.isfinite(var)
        else math.nan
    )


def _point(label, impacts, res, tie_poisson) -> SweepPoint:
    p = dict(res.parameters)
    values = {
        **{k: p[k] for k in ("E_storage", "E_loss", "G_storage", "G_loss")},
        "tan_E": p["E_loss"] / p["E_storage"],
        "tan_G": p["G_loss"] / p["G_storage"],
    }
    std = {k: res.std_errors[k] for k in ("E_storage", "E_loss", "G_storage", "G_loss")}
    std.update(
        tan_E=_tangent_error(res, "E_loss", "E_storage"),
        tan_G=_tangent_error(res, "G_loss", "G_storage"),
    )
    if tie_poisson is not None:  # G' = E' / (2 (1 + nu)) exactly
        std["G_storage"] = std["E_storage"] / (2.0 * (1.0 + tie_poisson))
    scenes = vi.Scene(
        impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin
    )
    w = np.asarray(impact_frequencies(res.material, scenes))
    return SweepPoint(
        label,
        impacts.n_rows,
        (float(np.median(w)), float(w.min()), float(w.max())),
        values,
        std,
        res.adequate,
        res.converged,
    )


def frequency_sweep(
    impacts,
    groups=None,
    *,
    bins=5,
    method=None,
    fix=None,
    tie_poisson=None,
    bounds=None,
    max_deformation=MAX_DEFORMATION,
) -> Sweep:
    """Constant moduli per group of impacts, at the frequencies each group probes: E'(omega),
    E''(omega), tan_E(omega) and the same in shear, as a DMA gives them.

    Args:
        impacts: ``fitting.Impacts``. groups: a label per row (default: the ``group`` column, else
            ``bins`` bins of v_normal with equal row counts). method: default ``vi.Similarity()``.
        fix: held parameters; k_p in it is held in every group, else k_p is estimated once from all
            rows.
        tie_poisson: nu, G' = E' / (2 (1 + nu)) in every group.
        bounds: as ``fitting.fit`` (the k_p bounds of the estimate from all rows).
        max_deformation: as ``fitting.fit``, in every group.
    Returns a ``Sweep`` with one ``SweepPoint`` per group, ordered by omega*.
    """
    fix = dict(fix or {})
    kw = dict(method=method, tie_poisson=tie_poisson, max_deformation=max_deformation)
    if "k_p" in fix:
        k_p, source = float(fix["k_p"]), "fixed"
    else:
        whole = fit(impacts, fix=fix, bounds=bounds, **kw)
        k_p = float(whole.parameters["k_p"])
        source = (
            "held at the default sqrt(2) (all rows do not determine it), and in every group"
            if "k_p" in whole.held
            else "estimated from all rows (constant moduli), then held in every group"
        )
    labels = group_labels(impacts, groups, bins)
    points = []
    for label in dict.fromkeys(labels):
        rows = np.flatnonzero(labels == label)
        part = impacts.subset(rows)
        res = fit(part, fix={**fix, "k_p": k_p}, **kw)
        points.append(_point(str(label), part, res, tie_poisson))
    points.sort(key=lambda p: p.omega[0])
    return Sweep(tuple(points), k_p, source)


def sweep_text(sweep) -> str:
    """The sweep as a table: one line per group."""
    head = (
        f"{'group':24s} {'n':>4s} {'omega* [rad/s]':>22s} {'E_storage':>18s} {'E_loss':>18s} "
        f"{'tan_E':>16s} {'G_storage':>18s} {'tan_G':>16s}"
    )
    lines = [f"k_p = {sweep.k_p:.6g} ({sweep.k_p_source})", head]

    def cell(p, q, width):
        v, s = p.values[q], p.std_errors[q]
        text = f"{v:.4g} +- {s:.2g}" if math.isfinite(s) else f"{v:.4g} (undet.)"
        return f"{text:>{width}s}"

    for p in sweep.points:
        w = f"{p.omega[0]:.4g} ({p.omega[1]:.3g}-{p.omega[2]:.3g})"
        lines.append(
            f"{p.label[:24]:24s} {p.n_rows:4d} {w:>22s} {cell(p, 'E_storage', 18)} "
            f"{cell(p, 'E_loss', 18)} "
            f"{cell(p, 'tan_E', 16)} {cell(p, 'G_storage', 18)} {cell(p, 'tan_G', 16)}"
            + ("" if p.converged else "  (not converged)")
        )
    return "\n".join(lines)


def plot_sweep(sweep, path, models=()) -> None:
    """E'(omega), E''(omega) and tan_E(omega) with error bars; each fitted model in ``models`` (a
    dict name -> rate-model instance) as a curve over the probed range. Written atomically."""
    # matplotlib when a figure is drawn: its import would cost every run
    from matplotlib.figure import Figure

    w = np.array([p.omega[0] for p in sweep.points])
    fig = Figure(figsize=(11, 3.6), layout="constrained")
    axes = fig.subplots(1, 3)
    grid = np.geomspace(w.min() / 1.5, w.max() * 1.5, 200)
    for ax, q, unit in zip(axes, ("E_storage", "E_loss", "tan_E"), ("Pa", "Pa", "-")):
        y = np.array([p.values[q] for p in sweep.points])
        e = np.array([p.std_errors[q] for p in sweep.points])
        ax.errorbar(
            w,
            y,
            yerr=np.where(np.isfinite(e), e, 0.0),
            fmt="o",
            color="k",
            capsize=3,
            label="groups",
        )
        for (name, model), style in zip(dict(models).items(), ("-", "--", ":", "-.") * 4):
            S, L = (np.asarray(a) for a in model.modulus("E", grid))
            ax.plot(grid, {"E_storage": S, "E_loss": L, "tan_E": L / S}[q], style, label=name)
        ax.set_xscale("log")
        ax.set_xlabel("omega* [rad/s]")
        ax.set_ylabel(f"{q} [{unit}]")
    axes[0].legend(fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
