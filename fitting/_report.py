"""Plain-text and plotted reports of a ``FitResult``."""

from __future__ import annotations

import math

import numpy as np

from ._transforms import PARAMETERS

UNITS = {"E_storage": "Pa", "E_loss": "Pa", "G_storage": "Pa", "G_loss": "Pa", "k_p": "-"}


def table(result) -> str:
    lines = [f"{'parameter':<10} {'value':>12} {'std.error':>12} {'rel.error':>9}  {'unit':<4} determined"]
    for n in PARAMETERS:
        v, se = result.parameters[n], result.std_errors[n]
        if n in result.fixed:
            tag = "fixed"
        else:
            tag = "yes" if result.determined[n] else "NO (undetermined)"
        se_s = "-" if not math.isfinite(se) or n in result.fixed else f"{se:.4g}"
        rel = "-" if not math.isfinite(se) or n in result.fixed or v == 0 else f"{se / abs(v) * 100:.2f}%"
        lines.append(f"{n:<10} {v:>12.6g} {se_s:>12} {rel:>9}  {UNITS[n]:<4} {tag}")
    return "\n".join(lines)


def quality(result) -> str:
    lines = [f"fit: {result.status}", f"rows: {result.n_rows}; loss (mean 0.5 r^2): {result.loss:.6g}"]
    for o, r in result.residuals.items():
        rr = r[~np.isnan(r)]
        lines.append(f"  {o:<18} n = {rr.size:<4d} RMS weighted residual = {np.sqrt(np.mean(rr**2)):.4g}")
    ident = result.identifiability
    cond = "inf" if not math.isfinite(ident.condition_number) else f"{ident.condition_number:.3g}"
    lines.append(f"identifiability: condition number of J^T J (log-parameters) = {cond}")
    lines += [f"warning: {w}" for w in ident.warnings]
    return "\n".join(lines)


def plot(result, impacts, path) -> None:
    """Measured against predicted, one panel per observable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viscoimpact_jax._io import atomic_savefig

    obs = list(result.predictions)
    fig, axes = plt.subplots(1, len(obs), figsize=(4 * len(obs), 4), squeeze=False)
    for ax, o in zip(axes[0], obs):
        y, p = impacts.observed[o], result.predictions[o]
        m = ~np.isnan(y)
        sig = impacts.sigma.get(o)
        ax.errorbar(p[m], y[m], yerr=None if sig is None else sig[m], fmt="o", ms=3, alpha=0.8)
        lo, hi = min(p[m].min(), y[m].min()), max(p[m].max(), y[m].max())
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlabel(f"predicted {o}")
        ax.set_ylabel(f"measured {o}")
    fig.suptitle("viscoimpact fit: measured against predicted")
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)
