"""Identifiability: which parameters and combinations the data determine, from J^T J at the
optimum."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from .._problem.transforms import PARAMETERS

NULL_RTOL = 1e-9  # eigenvalues below NULL_RTOL * max are treated as zero (undetermined directions)
# the largest component along the undetermined directions of a (unit) combination that still counts
# as determined. The undetermined direction is known only to the noise: at the stiff edge of
# benchmarks/coverage.py the components of E' k_p and tan_E scattered over 4e-7 to 8e-5 between
# noise draws. 1e-3 of a log-spread of a few units along that direction moves the combination by a
# few 1e-3 in log.
ROW_SPACE_TOL = 1e-3
# A parameter or direction whose Gauss-Newton standard error in log exceeds WEAK_LOG_STD (a factor
# e^0.5 = 1.65 at 1 sigma) is weakly determined; a combination of two such parameters whose standard
# error in log is below WELL_DETERMINED_LOG_STD (5 %) is reported beside them as well determined.
WEAK_LOG_STD = 0.5
WELL_DETERMINED_LOG_STD = 0.05


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """What the data determine, from J^T J of the weighted residuals in log-parameter space.

    names: the log-parameters analysed (free ones); eigenvalues (ascending) and eigenvectors
        (columns);
    condition_number: max/min eigenvalue (inf when singular); determined: name -> bool for all five;
    undetermined_combinations / determined_combinations: plain-language statements; warnings: list;
    determined_forms: each determined combination as parameter -> exponent
        (``FitResult.combination`` gives its
    value and standard error).
    """

    names: tuple
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    condition_number: float
    determined: dict
    determined_combinations: list
    undetermined_combinations: list
    warnings: list
    determined_forms: list = dataclasses.field(default_factory=list)

    def null_component(self, u) -> float:
        """|component| of the unit vector u (over ``names``, in log-parameter space) along the
        undetermined directions; a combination counts as determined below ROW_SPACE_TOL."""
        return _null_component(self.eigenvalues, self.eigenvectors, u)


def _null_component(lam, vec, u) -> float:
    null = vec[:, lam <= NULL_RTOL * lam.max()] if lam.size else vec
    return float(np.linalg.norm(null.T @ u))


_PRETTY = {
    "E_storage": "E'",
    "E_loss": "E''",
    "G_storage": "G'",
    "G_loss": "G''",
    "k_p": "k_p",
    "friction": "mu",
}


def _combination_text(v, names) -> str:
    """A direction in log-parameter space as a monomial, e.g. (1, 1, -1) -> E'*E''/k_p."""
    v = np.asarray(v) / np.max(np.abs(v))
    v = v * np.sign(v[np.argmax(np.abs(v))])

    def power(n, c):
        return _PRETTY[n] if abs(abs(c) - 1) < 1e-4 else f"{_PRETTY[n]}^{abs(c):.3g}"

    num = [power(n, c) for n, c in zip(names, v) if c > 1e-6]
    den = [power(n, c) for n, c in zip(names, v) if c < -1e-6]
    text = "*".join(num) or "1"
    return text + (
        "/" + ("*".join(den) if len(den) == 1 else "(" + "*".join(den) + ")") if den else ""
    )


def _pair_forms(a, b) -> tuple:
    """The product and the ratio of two parameters as (text, exponents); a storage modulus goes
    below."""
    ratio = (
        (f"{_PRETTY[b]}/{_PRETTY[a]}", {b: 1.0, a: -1.0})
        if a.endswith("storage")
        else (f"{_PRETTY[a]}/{_PRETTY[b]}", {a: 1.0, b: -1.0})
    )
    return (f"{_PRETTY[a]}*{_PRETTY[b]}", {a: 1.0, b: 1.0}), ratio


def _exponent_vector(form, names) -> np.ndarray:
    return np.array([float(form.get(n, 0.0)) for n in names])


def identifiability(J_theta, names, structural_zero, fixed) -> Identifiability:
    JTJ = J_theta.T @ J_theta
    lam, vec = np.linalg.eigh(JTJ) if JTJ.size else (np.zeros(0), np.zeros((0, 0)))
    lam_max = float(lam.max()) if lam.size else 0.0
    null = lam <= NULL_RTOL * lam_max if lam.size else np.zeros(0, bool)
    cond = float(lam_max / lam.min()) if lam.size and lam.min() > 0 else math.inf
    # friction: only when fitted
    determined = {p: False for p in PARAMETERS if p != "friction" or p in names}
    null_vecs = vec[:, null] if lam.size else np.zeros((0, 0))
    for i, n in enumerate(names):
        determined[n] = not (null_vecs.shape[1] and np.any(np.abs(null_vecs[i]) > 1e-4))
    undetermined, determined_combos, forms, warnings = [], [], [], []
    for k in range(null_vecs.shape[1]):
        undetermined.append(
            f"{_combination_text(null_vecs[:, k], names)} is not determined by the data"
        )
    # determined simple combinations: single parameters, products and ratios of pairs in the row
    # space
    for n in names:
        if determined[n]:
            determined_combos.append(_PRETTY[n])
            forms.append({n: 1.0})
    basis = []
    if null_vecs.shape[1]:
        for a, b in itertools.combinations(names, 2):
            if determined[a] or determined[b]:
                continue
            for text, form in _pair_forms(a, b):
                u = _exponent_vector(form, names)
                u /= np.linalg.norm(u)
                in_rows = _null_component(lam, vec, u) < ROW_SPACE_TOL
                if in_rows and np.linalg.matrix_rank(np.array(basis + [u]), tol=1e-6) > len(basis):
                    basis.append(u)
                    determined_combos.append(text)
                    forms.append(form)
    for n in structural_zero:
        warnings.append(
            f"{_PRETTY[n]} ({n}): no observed column depends on it; left at its initial value "
            "(not a result)"
        )
    if undetermined:
        warnings.append("; ".join(undetermined))
    if null_vecs.shape[1] == 0 and cond > 1e12:
        warnings.append(
            f"J^T J is ill-conditioned (condition number {cond:.3g}): error bars are unreliable"
        )
    for n in fixed:
        if n in determined:
            determined[n] = False
    return Identifiability(
        tuple(names), lam, vec, cond, determined, determined_combos, undetermined, warnings, forms
    )


@dataclasses.dataclass(frozen=True)
class WeakDirections:
    """What the data determine only loosely, from cov(log p) at the optimum (Gauss-Newton).

    parameters: the determined free parameters whose standard error in log exceeds WEAK_LOG_STD;
    directions: each eigen-direction of cov(log p) beyond WEAK_LOG_STD as (monomial text, its
        1-sigma factor
    exp(std)); combinations: products and ratios of two of those parameters within
    WELL_DETERMINED_LOG_STD, as (text, exponents), each independent of those before it (best
    determined first).
    """

    parameters: tuple = ()
    directions: tuple = ()
    combinations: tuple = ()


def weak_directions(cov, names) -> WeakDirections:
    """The loosely determined parameters, directions and the well-determined pairs among them.

    cov: cov(log p) over ``names`` (k, k) [-], without the undetermined directions (``names``: the
        determined
    free parameters). Along a weak direction the loss is rarely quadratic, so the Gauss-Newton error
    bars of its parameters are only a guide; the pairs tell what the data do pin down (E' k_p and
    E''/E' where the contact stays small)."""
    C = np.asarray(cov, dtype=float).reshape(len(names), len(names))
    sd = np.sqrt(np.clip(np.diag(C), 0.0, None))
    weak = tuple(n for n, s in zip(names, sd) if s > WEAK_LOG_STD)
    if not weak:
        return WeakDirections()
    lam, vec = np.linalg.eigh(C)
    spread = np.sqrt(np.clip(lam, 0.0, None))
    directions = tuple(
        (_combination_text(vec[:, i], names), math.exp(spread[i]) if spread[i] < 700 else math.inf)
        for i in np.argsort(lam)[::-1]
        if spread[i] > WEAK_LOG_STD
    )
    pairs = []
    for a, b in itertools.combinations(weak, 2):
        for text, form in _pair_forms(a, b):
            u = _exponent_vector(form, names)
            s = math.sqrt(max(float(u @ C @ u), 0.0))
            if s < WELL_DETERMINED_LOG_STD:
                pairs.append((s, text, form, u))
    basis, chosen = [], []
    for _, text, form, u in sorted(pairs, key=lambda t: t[0]):
        if np.linalg.matrix_rank(np.array(basis + [u]), tol=1e-6) > len(basis):
            basis.append(u)
            chosen.append((text, form))
    return WeakDirections(weak, directions, tuple(chosen))
