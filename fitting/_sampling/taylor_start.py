"""Bootstrap refit starts from a third-order Taylor model of the weighted residuals at the point
estimate.

A refit minimizes sum_c w_c r_c(z)^2 over the cells c (row, observable) of its resample, with
weights w (a row's count, cases bootstrap) or its own observations (residuals bootstrap). Around the
point estimate z0 each cell's residual is expanded to third order in d = z - z0:

    r_c(z0 + d) ~ sum_|a|<=3 p_ca d^a,   p_ca = D^a r_c(z0) / a!,

with the second and third derivatives from central differences of J at 1 + 2k + 2
len(mixed_pairs(k)) points (``stencil``: 13 for k = 4), evaluated once for all refits by the fit's
own evaluation program. The square of that cubic is a polynomial of degree 6 in d whose coefficients
are linear in the weights (``squared``): a resample's polynomial is one product of its moments with
the cells' coefficients (``TaylorStarts.surrogate``), and two Newton iterations on it (``minimize``)
take about 1.5 ms for 100 refits, on the host. Its minimum is the refit's optimum up to the cubic's
error, O(|d|^4).

On the 1000 rows of ``benchmarks/bench_bootstrap.py`` (|d| ~ 1e-3-6e-3) the starts lay 3e-10
(median) to 3.6e-9 from the refits' optima, against 6e-6 to 9e-5 for one Gauss-Newton step (the
refits' xtol bound there: 2.4e-9), and 97-98 % of the refits passed the xtol test after one
evaluation of the model. Truncating the square at degree 4 instead left them 8e-8 (median) to 4e-5
away. On 200 rows without sigma columns (|d| up to 0.06) the starts lay 3e-6 (median) from the
optima: there they save a pass or two, not the whole refit
    (``fitting._sampling.bootstrap._refit_all``).
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from .._solver.trust_region import _gauss_newton


@functools.lru_cache(maxsize=None)
def monomials(k: int, degree: int) -> np.ndarray:
    """Exponents (n, k) of the monomials of total degree <= degree in k variables, by degree
    (cached: read-only)."""
    out = []
    for d in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(k), d):
            out.append(np.bincount(np.asarray(combo, int), minlength=k))
    e = np.asarray(out, int).reshape(-1, k)
    e.flags.writeable = False
    return e


def mixed_pairs(k: int) -> list:
    """The slot pairs (j, l) whose mixed points the stencil holds: every pair within each half of
    the slots (the first k // 2, the rest). Any three distinct slots put two in the same half, so
    each third derivative with three distinct indices, d_j d_l J_m, has a pair among them; one with
    a repeated index comes from the points on the axes (``derivatives``)."""
    halves = (range(k // 2), range(k // 2, k))
    return [pair for half in halves for pair in itertools.combinations(half, 2)]


def stencil(z0, h: float) -> np.ndarray:
    """The points (1 + 2k + 2 len(mixed_pairs(k)), k) at which J gives the second and third
    derivatives at z0: z0, z0 +- h e_j, and z0 +- h (e_j + e_l) for the ``mixed_pairs`` (13 points
    for k = 4, 19 for k = 5)."""
    z0 = np.asarray(z0, float)
    k = z0.shape[0]
    eye = np.eye(k)
    pts = [np.zeros(k)] + [s * eye[j] for j in range(k) for s in (1.0, -1.0)]
    pts += [s * (eye[j] + eye[l]) for j, l in mixed_pairs(k) for s in (1.0, -1.0)]
    return z0[None] + h * np.asarray(pts)


def derivatives(JT, h: float):
    """Second (cells, k, k) and third (cells, k, k, k) derivatives of every cell at z0 from JT (P,
    k, cells), the residuals' Jacobian (transposed) at the ``stencil`` points; errors O(h^2) and
    O(eps / h^2).

    With S_u = J(z0 + h u) + J(z0 - h u) - 2 J(z0) = h^2 D_u^2 J + O(h^4): d_j d_j J = S_(e_j) /
    h^2, and d_j d_l J = (S_(e_j + e_l) - S_(e_j) - S_(e_l)) / (2 h^2)."""
    _, k, cells = JT.shape
    J0, plus, minus = JT[0], JT[1 : 2 * k + 1 : 2], JT[2 : 2 * k + 1 : 2]
    K = np.transpose(plus - minus, (2, 0, 1)) / (2.0 * h)  # K[c, j, l] = d_j J_l
    K = 0.5 * (K + np.transpose(K, (0, 2, 1)))
    S = plus + minus - 2.0 * J0[None]  # (k, k, cells): S_(e_j), for every J_m
    T = np.full((cells, k, k, k), np.nan)
    # every third derivative with a repeated index: d_j d_j J_m and its permutations
    for j in range(k):
        for m in range(k):
            T[:, j, j, m] = T[:, j, m, j] = T[:, m, j, j] = S[j, m] / (h * h)
    i = 2 * k + 1
    for j, l in mixed_pairs(k):
        # d_j d_l J_m, (k, cells)
        mixed = (JT[i] + JT[i + 1] - 2.0 * J0 - S[j] - S[l]) / (2.0 * h * h)
        for m in range(k):
            if m not in (j, l):
                for a, b, c in itertools.permutations((j, l, m)):
                    T[:, a, b, c] = mixed[m]
        i += 2
    return K, T


def taylor_coefficients(r, JT0, K, T, exponents) -> np.ndarray:
    """p (cells, n3): the coefficient D^a r / a! of each monomial a of ``exponents`` (degree <= 3),
    from r (cells,), J^T (k, cells), K and T (``derivatives``)."""
    cols = []
    for a in exponents:
        idx = np.repeat(np.arange(a.size), a)
        fact = math.prod(math.factorial(int(x)) for x in a)
        if idx.size == 0:
            cols.append(r)
        elif idx.size == 1:
            cols.append(JT0[idx[0]])
        elif idx.size == 2:
            cols.append(K[:, idx[0], idx[1]] / fact)
        else:
            cols.append(T[:, idx[0], idx[1], idx[2]] / fact)
    return np.stack(cols, axis=1)


# the most coefficients (cells x monomials of degree <= 6) the model holds: 134 MB in float64; a
# larger problem
# starts its refits one Gauss-Newton step from the point estimate instead (``fitting.bootstrap``)
MAX_ENTRIES = 2**24


def squared(p, k: int):
    """The coefficients (cells, n6) over ``monomials(k, 6)`` of the square of each cell's cubic
    model p (cells, n3) (``taylor_coefficients``)."""
    e3, e6 = monomials(k, 3), monomials(k, 6)
    index = {tuple(a): i for i, a in enumerate(e6)}
    pT = np.ascontiguousarray(p.T)  # (n3, cells): each product below runs over contiguous rows
    phiT = np.zeros((len(e6), p.shape[0]))
    for i, a in enumerate(e3):
        phiT[index[tuple(2 * a)]] += pT[i] * pT[i]
        for j in range(i + 1, len(e3)):
            phiT[index[tuple(a + e3[j])]] += 2.0 * pT[i] * pT[j]  # p_i p_j and p_j p_i
    return phiT.T


class TaylorStarts:
    """The refits' starts from the cubic model of every cell at z0 (k,): r0 (cells,), the residuals
    at z0, JT (P, k, cells), their Jacobian at the ``stencil`` points of step h, keep (n_obs, n),
    the observed cells."""

    def __init__(self, z0, r0, JT, h: float, keep):
        k = z0.shape[0]
        K, T = derivatives(JT, h)
        self.p = taylor_coefficients(r0, JT[0], K, T, monomials(k, 3))
        phi = squared(self.p, k)
        # (n, n6): a row's cells together
        self.per_row = phi.reshape(keep.shape + phi.shape[1:]).sum(axis=0)
        self.total = self.per_row.sum(axis=0)
        self.z0, self.r0, self.keep = z0, r0, np.asarray(keep).reshape(-1)
        self._surrogates = {}

    @staticmethod
    def fits(n_cells: int, k: int) -> bool:
        """Whether the model of n_cells cells in k slots stays within MAX_ENTRIES coefficients."""
        return n_cells * math.comb(k + 6, 6) <= MAX_ENTRIES

    def surrogate(self, kind: str) -> dict:
        """What ``refined_starts`` needs besides a resample's moments: z0, and the polynomial of a
        resample with moments w, offset + w @ matrix (whose columns are the first of offset's).
        Cases (w: row counts, (n,)): the rows' squared models summed with their counts. Residuals
        (w: the resample's weighted residuals at z0, (cells,)): the squared model with each cell's
        constant shifted from r0 to w."""
        if kind not in self._surrogates:
            if kind == "cases":
                self._surrogates[kind] = {
                    "z0": self.z0,
                    "offset": np.zeros(self.per_row.shape[1]),
                    "matrix": self.per_row,
                }
            else:
                offset = self.total.copy()
                offset[: self.p.shape[1]] -= 2.0 * self.r0 @ self.p
                self._surrogates[kind] = {"z0": self.z0, "offset": offset, "matrix": 2.0 * self.p}
        return self._surrogates[kind]

    def moments(self, counts=None, obs=None, pred=None, scale=None):
        """The moments (b, n) of cases resamples with row counts (b, n), or (b, cells) of residuals
        resamples with observations obs (b, n_obs, n): their weighted residuals at z0
        (``surrogate``)."""
        if counts is not None:
            return counts.astype(float)
        with np.errstate(all="ignore"):
            r = np.nan_to_num((pred[None] - obs) / scale[None]).reshape(obs.shape[0], -1)
        return np.where(self.keep[None], r, 0.0)


def refined_starts(surrogate, moments, z_start, radius: float):
    """Each refit's start (b, k): the minimum of its polynomial (``TaylorStarts.surrogate``) by
    Newton's method from z_start (b, k), or z_start where Newton fails (``minimize``)."""
    z0, offset = surrogate["z0"], surrogate["offset"]
    # the residuals' matrix holds the cubic's coefficients alone: the rest are 0
    w = moments @ surrogate["matrix"]
    coef = offset[None] + np.pad(w, ((0, 0), (0, offset.shape[0] - w.shape[1])))
    return z0[None] + minimize(coef, z_start - z0[None], z0.shape[0], radius)


@functools.lru_cache(maxsize=None)
def derivative_tables(k: int):
    """Gathers that give the coefficients of a polynomial's first and second derivatives from its
    own, over ``monomials(k, 6)``: for the first, per slot a, the source monomial of each monomial b
    of degree <= 5 (index of b + e_a) and its factor (b_a + 1), (k, n5) each; for the second, per
    pair (a, c), those of each monomial of degree <= 4, (k, k, n4) each."""
    e6 = monomials(k, 6)
    index = {tuple(a): i for i, a in enumerate(e6)}
    n5, n4 = math.comb(k + 5, 5), math.comb(k + 4, 4)
    eye = np.eye(k, dtype=int)
    src1 = np.array([[index[tuple(b + eye[a])] for b in e6[:n5]] for a in range(k)])
    fac1 = np.array([[b[a] + 1 for b in e6[:n5]] for a in range(k)], float)
    src2 = np.array(
        [[[index[tuple(b + eye[a] + eye[c])] for b in e6[:n4]] for c in range(k)] for a in range(k)]
    )
    fac2 = np.array(
        [
            [
                [
                    (b[a] + 1 + (a == c)) * (b[c] + 1) if a != c else (b[a] + 2) * (b[a] + 1)
                    for b in e6[:n4]
                ]
                for c in range(k)
            ]
            for a in range(k)
        ],
        float,
    )
    return src1, fac1, src2, fac2


def minimize(coef, d0, k: int, radius: float, iterations: int = 2) -> np.ndarray:
    """Newton's method on the polynomials coef (B, n6) over ``monomials(k, 6)`` from d0 (B, k); two
    iterations take a start one Gauss-Newton step from the point estimate (about |d|^2 from the
    minimum) to the rounding floor. Each step is the refits' own
    (``fitting._solver.trust_region._gauss_newton``: directions with an eigenvalue below 1e-12 of
    the largest are left alone). A refit whose Newton point is not finite, is farther than
    ``radius`` from the point estimate, or has a larger gradient than d0 keeps d0."""
    src1, fac1, src2, fac2 = derivative_tables(k)
    D1, D2 = coef[:, src1] * fac1[None], coef[:, src2] * fac2[None]  # (B, k, n5), (B, k, k, n4)
    e5, n4 = monomials(k, 5), src2.shape[2]
    cols = np.arange(k)[None, :]

    def gradient(d):
        powers = d[:, :, None] ** np.arange(6)[None, None, :]  # (B, k, 6)
        m = np.prod(powers[:, cols, e5], axis=-1)  # (B, n5): the monomials of degree <= 5 at d
        return np.einsum("bkn,bn->bk", D1, m), m

    d, g0 = d0, None
    with np.errstate(all="ignore"):  # a failed start is caught below, without warnings
        for _ in range(iterations):
            g, m = gradient(d)
            g0 = g if g0 is None else g0
            _, V, _, _, step = _gauss_newton(np.einsum("bkln,bn->bkl", D2, m[:, :n4]), g, np)
            d = d + np.einsum("bkl,bl->bk", V, step)
        g = gradient(d)[0]
        ok = (
            np.all(np.isfinite(d), axis=1)
            & (np.linalg.norm(d, axis=1) <= radius)
            & (np.linalg.norm(g, axis=1) <= np.linalg.norm(g0, axis=1))
        )
    return np.where(ok[:, None], d, d0)
