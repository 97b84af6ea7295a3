"""The worked example of section 5 of the paper: inputs, printed numbers, and their reproduction.

Some printed numbers of the example cannot be reproduced from the printed equations; the table marks
them.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ._io import atomic_savefig
from ._material import Material
from ._result import REBOUND_FIELDS
from ._scene import Scene
from ._simulate import trajectory


def paper_example() -> tuple[Material, Scene]:
    """Section 5: R = 10 mm steel ball (rho = 7800 kg/m^3) on an elastomer, E' = 2 MPa
    (docs/model.md A19), nu = 0.5 so G' = E'/3 (docs/model.md A21), tan_E = tan_G = 0.2, k_p =
    sqrt(2), k_h = 1, V0x = V0y = 1 m/s."""
    material = Material.from_poisson(2e6, 0.2, 0.5, 0.2, math.sqrt(2.0), 1.0)
    scene = Scene.sphere(0.01, 7800.0, 1.0, 1.0, 0.0)
    return material, scene


@dataclasses.dataclass(frozen=True)
class PrintedValue:
    name: str  # what the paper prints
    printed: float
    unit: str
    key: str  # how to compute it from the model's values (see ``_computed``)
    reason: str  # why it is not reproduced to its digits (docs/model.md B)
    digits: int  # significant digits printed


_REPRODUCIBLE_WITHIN = 1.1  # percent, docs/model.md B: omega_x, omega_s, tau_s, pi/(4 omega_s)

PRINTED = (
    PrintedValue("m", 32.67, "g", "mass_g", "", 4),
    PrintedValue("k_x (39)", 0.68, "-", "restitution", "", 2),
    PrintedValue("x_m (41)", 1.4, "mm", "x_m_mm", "", 2),
    PrintedValue(
        "omega_x (78)",
        563.6,
        "1/s",
        "omega_x",
        "docs/model.md B: (78) evaluated with x_m = 1.4609 mm, which the paper never derives",
        4,
    ),
    PrintedValue(
        "omega_s (82)",
        881.0,
        "1/s",
        "omega_s",
        "docs/model.md B: with the stated inputs omega_s < omega_0s = 877.85, so 881 is out of "
        "reach",
        3,
    ),
    PrintedValue(
        "tau_x = pi/omega_x",
        5.855,
        "ms",
        "tau_x_ms",
        "docs/model.md B: pi/536.6, 563.6 keyed in as 536.6",
        4,
    ),
    PrintedValue(
        "tau_1",
        2.37,
        "ms",
        "tau_1_ms",
        "docs/model.md B: Eq. (38) with tau_x = 5.855 ms, not Eq. (36)",
        3,
    ),
    PrintedValue("tau_s = pi/omega_s", 3.566, "ms", "tau_s_ms", "docs/model.md B: pi/881", 4),
    PrintedValue("pi/(4 omega_s)", 0.89, "ms", "t_quarter_ms", "docs/model.md B: pi/(4*881)", 2),
    PrintedValue(
        "pi/(2 omega_s)", 1.763, "ms", "t_half_ms", "docs/model.md B: pi/(2*881) = 1.783, a typo", 4
    ),
)

SAMPLE_LABELS = ("pi/(4 omega_s)", "pi/(2 omega_s)", "tau_1", "tau_s", "tau_x")
PRINTED_TIMES_MS = (0.89, 1.763, 2.37, 3.566, 5.86)
PRINTED_YS_MM = (0.674, 0.72, 0.351, -0.792, -0.95)
PRINTED_YPHI_MM = (0.154, 1.063, 1.44, 3.12, 4.864)
PRINTED_Y_MM = (0.828, 1.183, 1.791, 3.041, 3.914)
_YS_REASON = (
    "docs/model.md B: no reading of the text reproduces the printed y_s(t) (~55,000 readings tried)"
)
_Y_REASONS = {
    "y": {
        1: "docs/model.md B: printed y = 1.183 is a typo (y_s + y_phi = 1.783)",
        3: "docs/model.md B: printed y = 3.041 is a slip (Eq. 18 gives 2.321)",
    }
}


def sample_times(rebound) -> np.ndarray:
    """The five sampling times of section 5 evaluated with the model's own frequencies [s]."""
    w_s = float(rebound.omega_s)
    return np.array(
        [
            math.pi / (4 * w_s),
            math.pi / (2 * w_s),
            float(rebound.compression_time),
            math.pi / w_s,
            float(rebound.contact_time),
        ]
    )


def _significant(x: float, digits: int) -> float:
    return float(f"{x:.{digits}g}")


def classify(printed: float, computed: float, digits: int, reason: str) -> str:
    """'reproduced' (equal to the printed digits), 'within x %' (<= 1.1 %), or 'not reproducible:
    reason'."""
    if _significant(computed, digits) == _significant(printed, digits):
        return "reproduced"
    rel = abs(computed - printed) / abs(printed) * 100.0
    if rel <= _REPRODUCIBLE_WITHIN:
        return f"within {rel:.2f} % ({reason})" if reason else f"within {rel:.2f} %"
    return f"not reproducible ({reason or 'no erratum'})"


def example_rows(rebound, traj, scene) -> list[dict]:
    """One row per number printed in section 5: printed, computed, relative difference, status."""
    values = {
        "mass_g": float(scene.mass) * 1e3,
        "restitution": float(rebound.restitution),
        "x_m_mm": float(rebound.max_compression) * 1e3,
        "omega_x": float(rebound.omega_x),
        "omega_s": float(rebound.omega_s),
        "tau_x_ms": float(rebound.contact_time) * 1e3,
        "tau_1_ms": float(rebound.compression_time) * 1e3,
        "tau_s_ms": math.pi / float(rebound.omega_s) * 1e3,
        "t_quarter_ms": math.pi / (4 * float(rebound.omega_s)) * 1e3,
        "t_half_ms": math.pi / (2 * float(rebound.omega_s)) * 1e3,
    }
    rows = []
    for p in PRINTED:
        c = values[p.key]
        rows.append(
            dict(
                quantity=p.name,
                unit=p.unit,
                printed=p.printed,
                computed=c,
                rel_diff=(c - p.printed) / p.printed,
                status=classify(p.printed, c, p.digits, p.reason),
            )
        )
    series = {
        "y_s": (traj.y_s, PRINTED_YS_MM),
        "y_phi": (traj.y_phi, PRINTED_YPHI_MM),
        "y": (traj.y, PRINTED_Y_MM),
    }
    for name, (computed, printed) in series.items():
        for i, (label, pv) in enumerate(zip(SAMPLE_LABELS, printed)):
            c = float(np.asarray(computed)[i]) * 1e3
            reason = _Y_REASONS.get(name, {}).get(
                i,
                _YS_REASON
                if name == "y_s"
                else "docs/model.md B: follows from the printed y_s, which is not reproducible",
            )
            digits = max(len(str(abs(pv)).replace(".", "").lstrip("0")), 1)
            rows.append(
                dict(
                    quantity=f"{name}({label})",
                    unit="mm",
                    printed=pv,
                    computed=c,
                    rel_diff=(c - pv) / pv,
                    status=classify(pv, c, digits, reason),
                )
            )
    return rows


def example_json(rebound, traj) -> dict:
    """The Rebound fields plus ys_mm, y_phi_mm, y_mm at the five sampling times."""
    out = {}
    for f in REBOUND_FIELDS:
        v = np.asarray(getattr(rebound, f))
        out[f] = v.item() if v.dtype != bool else bool(v)
    out["sample_times_s"] = [float(t) for t in np.asarray(traj.t)]
    out["ys_mm"] = [float(v) * 1e3 for v in np.asarray(traj.y_s)]
    out["y_phi_mm"] = [float(v) * 1e3 for v in np.asarray(traj.y_phi)]
    out["y_mm"] = [float(v) * 1e3 for v in np.asarray(traj.y)]
    return out


def plot_figure3(material, scene, rebound, path, method=None) -> None:
    """The paper's Figure 3: y_s, y_phi and y against t over the contact, printed points
    overlaid."""
    from matplotlib.figure import Figure  # not pyplot: the caller's backend is left alone

    t = jnp.linspace(
        0.0, float(rebound.contact_time), 400, dtype=jnp.asarray(rebound.contact_time).dtype
    )
    tr = trajectory(material, scene, t, method=method)
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    t_ms = np.asarray(t) * 1e3
    for name, series, printed, color in (
        ("y_s", tr.y_s, PRINTED_YS_MM, "C0"),
        ("y_phi", tr.y_phi, PRINTED_YPHI_MM, "C1"),
        ("y", tr.y, PRINTED_Y_MM, "C2"),
    ):
        ax.plot(t_ms, np.asarray(series) * 1e3, color=color, label=f"{name} (plain reading)")
        ax.plot(
            PRINTED_TIMES_MS,
            printed,
            "o",
            mfc="none",
            color=color,
            label=f"{name} printed (section 5)",
        )
    ax.axhline(0.0, color="0.7", lw=0.8)
    ax.set_xlabel("t [ms]")
    ax.set_ylabel("displacement [mm]")
    ax.set_title("Goloshchapov (2019) Figure 3: tangential motion of the ball")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()

    atomic_savefig(fig, path)
