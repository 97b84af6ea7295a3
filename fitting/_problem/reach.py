"""The model's reach: rows whose observations a method cannot produce at any parameter value.

Angular momentum: the contact force of a sphere on a flat acts at the contact point, so the sphere's
angular momentum about that point is conserved by every contact law, the model's included (Eqs. 2,
5): with the centre's tangential velocity v_t and the spin omega (positive where R omega points
along v_t), m R (v_t + (2/5) R omega) is the same before and after (J = 2 m R^2 / 5). A row whose
exit velocity and exit spin break that beyond their sigmas (REACH_SIGMAS; without sigmas, by more
than MOMENTUM_RTOL of its value) is unreachable.

Checked before fitting, from each method's own bounds (``method.restitution_floor()``): restitution
falls with tan_E, and tan_E < 1/3 (Eq. 79), so no material gives a restitution below the method's
value at tan_E -> 1/3: (pi - 1) / (pi + 1) = 0.517 for the closed form, 0.152 for Eq. (25) with the
overlap contact end, 0.257 with the force end. Contact times of any positive value are reachable
(they scale with (k_p E')^(-2/5)); the tangential observables have no such simple bound and are not
checked.

Noise can put a measurement below the floor: with a sigma column a row is unreachable when even its
value plus REACH_SIGMAS sigma lies below the floor; without sigmas, when its value does.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import viscoimpact_jax as vi
from viscoimpact_jax._domain import RANGES


@dataclasses.dataclass(frozen=True)
class RowIssue:
    """A row of the impacts that the fit could not use as it stands. index: 0-based row of the
    ``Impacts``;
    row: its number in the CSV (header = row 1), or None for arrays; status: a ``Status`` name or
    "UNREACHABLE"; message: plain words."""

    index: int
    row: int | None
    status: str
    message: str

    @property
    def where(self) -> str:
        return f"row {self.row}" if self.row is not None else f"index {self.index}"

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


REACH_SIGMAS = 3.0
MOMENTUM_RTOL = 0.01  # without sigmas: a 1 % break of v_t + (2/5) R omega is no measurement noise


def row_number(impacts, index: int) -> int | None:
    """The CSV row (header = row 1) of a 0-based index, or None for impacts built from arrays."""
    return None if impacts.csv_rows is None else int(impacts.csv_rows[index])


def unreachable_rows(impacts, method) -> tuple:
    """``RowIssue``s (status "UNREACHABLE") for observed restitutions below
    ``method.restitution_floor()`` (by more than REACH_SIGMAS sigma where the sigma is given), and
    rows whose exit velocity and spin break the conservation of angular momentum about the contact
    point (module docstring)."""
    rows = {r.index: r for r in out_of_range_rows(impacts)}
    for r in (*_restitution_floor_rows(impacts, method), *momentum_rows(impacts)):
        rows.setdefault(r.index, r)
    return tuple(rows[i] for i in sorted(rows))


def out_of_range_rows(impacts) -> tuple:
    """``RowIssue``s (status "OUT_OF_RANGE") of the rows whose scene lies beyond the range in which
    the model's arithmetic stays finite (``viscoimpact_jax._domain.RANGES``, float64): no parameter
    gives them a value, and the fit always leaves them out."""
    lo, hi = RANGES["float64"]
    positive = np.stack([impacts.radius, impacts.mass, impacts.v_normal])
    signed = np.stack([impacts.v_tangential, impacts.spin])
    bad = np.any((positive < lo) | (positive > hi), axis=0) | np.any(np.abs(signed) > hi, axis=0)
    return tuple(
        RowIssue(
            int(i),
            row_number(impacts, int(i)),
            "OUT_OF_RANGE",
            f"the scene lies beyond the range {lo:g}-{hi:g} in which the model's arithmetic stays "
            "finite (radius, mass, v_normal at least the lower bound; every value at most the "
            "upper)",
        )
        for i in np.flatnonzero(bad)
    )


def momentum_rows(impacts) -> tuple:
    """``RowIssue``s of the rows whose observed exit velocity and spin break v_t + (2/5) R omega,
    the angular momentum about the contact point over m R [m/s] (module docstring)."""
    obs, sig = impacts.observed, impacts.sigma
    if "v_tangential_exit" not in obs or "spin_exit" not in obs:
        return ()
    R = impacts.radius
    before = impacts.v_tangential + 0.4 * R * impacts.spin
    after = obs["v_tangential_exit"] + 0.4 * R * obs["spin_exit"]
    d = after - before
    s_v, s_w = sig.get("v_tangential_exit"), sig.get("spin_exit")
    if s_v is not None and s_w is not None:
        sigma = np.sqrt(np.nan_to_num(s_v) ** 2 + (0.4 * R * np.nan_to_num(s_w)) ** 2)
        bad = np.abs(d) > REACH_SIGMAS * sigma
        how = lambda i: f"{abs(d[i]) / sigma[i]:.3g} sigma"  # noqa: E731
    else:
        scale = np.maximum(np.abs(before), np.abs(after))
        bad = np.abs(d) > MOMENTUM_RTOL * scale
        how = lambda i: f"{100 * abs(d[i]) / scale[i]:.3g} %"  # noqa: E731
    bad &= np.isfinite(d)
    return tuple(
        RowIssue(
            int(i),
            row_number(impacts, int(i)),
            "UNREACHABLE",
            "v_tangential_exit and spin_exit break the conservation of angular momentum about the "
            "contact "
            f"point: v_t + (2/5) R omega = {before[i]:.4g} m/s before, {after[i]:.4g} m/s after "
            f"({how(i)}); "
            "no contact law of a sphere on a flat changes it, so no parameter can produce this row",
        )
        for i in np.flatnonzero(bad)
    )


def _restitution_floor_rows(impacts, method) -> tuple:
    """The rows whose restitution lies below the method's floor (``unreachable_rows``)."""
    if "restitution" not in impacts.observed:
        return ()
    floor = method.restitution_floor()
    e = impacts.observed["restitution"]
    sigma = impacts.sigma.get("restitution")
    margin = np.zeros_like(e) if sigma is None else REACH_SIGMAS * np.nan_to_num(sigma)
    name = type(method).__name__
    within = "" if sigma is None else f" by more than {REACH_SIGMAS:g} sigma"
    return tuple(
        RowIssue(
            int(i),
            row_number(impacts, int(i)),
            "UNREACHABLE",
            f"restitution {e[i]:.4g} is below {floor:.4g}{within}, the lowest that {name} gives at "
            "any "
            "material (tan_E -> 1/3, Eq. 79)",
        )
        for i in np.flatnonzero(~np.isnan(e) & (e + margin < floor))
    )


def row_issues(impacts, kept, status) -> tuple:
    """``RowIssue``s of the rows whose Status at the optimum is not SUCCESSFUL: ``kept`` maps the
    status's entries to row indices of ``impacts``."""
    out = []
    for j in np.flatnonzero(np.asarray(status) != 0):
        code = vi.Status(int(status[j]))
        i = int(kept[j])
        out.append(RowIssue(i, row_number(impacts, i), code.name, code.message))
    return tuple(out)
