"""The model's reach: rows whose observations a method cannot produce at any parameter value.

Checked before fitting, from each method's own bounds (``method.restitution_floor()``): restitution falls with
tan_E, and tan_E < 1/3 (Eq. 79), so no material gives a restitution below the method's value at tan_E -> 1/3:
(pi - 1) / (pi + 1) = 0.517 for the closed form, 0.152 for Eq. (25) with the overlap contact end, 0.257 with
the force end. Contact times of any positive value are reachable (they scale with (k_p E')^(-2/5)); the
tangential observables have no such simple bound and are not checked.

Noise can put a measurement below the floor: with a sigma column a row is unreachable when even its value plus
REACH_SIGMAS sigma lies below the floor; without sigmas, when its value does.
"""

from __future__ import annotations

import numpy as np

import viscoimpact_jax as vi

from ._result import RowIssue

REACH_SIGMAS = 3.0


def row_number(impacts, index: int) -> int | None:
    """The CSV row (header = row 1) of a 0-based index, or None for impacts built from arrays."""
    return None if impacts.csv_rows is None else int(impacts.csv_rows[index])


def unreachable_rows(impacts, method) -> tuple:
    """``RowIssue``s (status "UNREACHABLE") for observed restitutions below ``method.restitution_floor()``
    (by more than REACH_SIGMAS sigma where the sigma is given)."""
    if "restitution" not in impacts.observed:
        return ()
    floor = method.restitution_floor()
    e = impacts.observed["restitution"]
    sigma = impacts.sigma.get("restitution")
    margin = np.zeros_like(e) if sigma is None else REACH_SIGMAS * np.nan_to_num(sigma)
    name = type(method).__name__
    within = "" if sigma is None else f" by more than {REACH_SIGMAS:g} sigma"
    return tuple(
        RowIssue(int(i), row_number(impacts, int(i)), "UNREACHABLE",
                 f"restitution {e[i]:.4g} is below {floor:.4g}{within}, the lowest that {name} gives at any "
                 "material (tan_E -> 1/3, Eq. 79)")
        for i in np.flatnonzero(~np.isnan(e) & (e + margin < floor)))


def row_issues(impacts, kept, status) -> tuple:
    """``RowIssue``s of the rows whose Status at the optimum is not SUCCESSFUL: ``kept`` maps the status's
    entries to row indices of ``impacts``."""
    out = []
    for j in np.flatnonzero(np.asarray(status) != 0):
        code = vi.Status(int(status[j]))
        i = int(kept[j])
        out.append(RowIssue(i, row_number(impacts, i), code.name, code.message))
    return tuple(out)
