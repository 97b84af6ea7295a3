"""Draw docs/img/convention.png: the lab's signs of docs/csv.md ("Signs").

Run: python scripts/make_convention_figure.py
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Arc, Circle, FancyArrowPatch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "docs", "img", "convention.png")


def arrow(ax, start, end, text, where, **kw):
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=14, lw=1.6, **kw))
    ax.annotate(text, where, ha="center", va="center", fontsize=10)


def main():
    fig, ax = plt.subplots(figsize=(5.2, 3.2), dpi=150)
    ax.plot([-2.2, 2.6], [0, 0], color="k", lw=1.2)
    ax.fill_between([-2.2, 2.6], [-0.25, -0.25], [0, 0], color="0.85")
    ax.add_patch(Circle((0, 1), 1, fill=False, lw=1.4))
    ax.plot([0], [1], "k.", ms=5)
    arrow(ax, (0, 1), (0, 0.35), "$v_n$ > 0\n(towards)", (-0.45, 0.6), color="C0")
    arrow(ax, (0, 1), (0.8, 1), "$v_t$ > 0", (0.55, 1.18), color="C1")
    ax.add_patch(Arc((0, 1), 1.2, 1.2, theta1=30, theta2=150, lw=1.4, color="C2"))
    arrow(ax, (0.52, 1.3), (0.56, 1.23), r"$\omega$ > 0 (topspin)", (0, 2.12), color="C2")
    arrow(ax, (0, 0), (0.9, 0), "", (0, 0), color="C3")
    ax.annotate(
        r"contact point: $v_t - R\,\omega$",
        (1.0, -0.15),
        ha="left",
        va="top",
        fontsize=9,
        color="C3",
    )
    ax.annotate("+t", (2.45, 0.12), fontsize=10)
    ax.set_xlim(-2.2, 2.6)
    ax.set_ylim(-0.5, 2.3)
    ax.set_aspect("equal")
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(OUT)
    print(f"wrote {os.path.normpath(OUT)}")


if __name__ == "__main__":
    main()
