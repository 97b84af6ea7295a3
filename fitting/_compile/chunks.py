"""The host loop's evaluation of large data, chunk by chunk: J^T J, J^T r and the cost summed over
chunks of rows, the residuals, J^T and the report rows put back in row order.

Memory is then bounded by the chunk, and data of any size runs one of a few compiled programs: data
of more than CHUNK_ROWS rows are cut into as few chunks as it takes, each the same multiple of
CHUNK_GRAIN rows (at most CHUNK_ROWS / CHUNK_GRAIN shapes, and less than CHUNK_GRAIN rows of padding
per chunk).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

CHUNK_ROWS = 4096
CHUNK_GRAIN = 512


def chunk_size(n: int, size: int | None = None) -> int:
    """The rows of each chunk of data of n rows (n: one piece)."""
    size = CHUNK_ROWS if size is None else size
    m = max(-(-n // size), 1)
    if m == 1:
        return n
    return -(-n // m // CHUNK_GRAIN) * CHUNK_GRAIN if size >= CHUNK_GRAIN else size


def row_chunks(data, size, shared=()):
    """(chunks, rows): ``data`` (the packed rows: every leaf's last axis, but the entries named in
    ``shared``, which every chunk holds whole) cut into chunks of ``chunk_size(rows, size)`` rows on
    the device, the last padded with copies of its last row, unobserved (they add nothing to a
    residual or its derivative)."""
    host = jax.device_get({k: v for k, v in data.items() if k not in shared})
    n = host["mask"].shape[-1]
    size = chunk_size(n, size)
    if size == n:
        return [data], n
    m = -(-n // size)

    def padded(a):
        a = np.asarray(a)
        return np.concatenate([a, np.repeat(a[..., -1:], m * size - n, axis=-1)], axis=-1)

    full = jax.tree_util.tree_map(padded, host)
    full["mask"][..., n:] = False
    whole = {k: data[k] for k in shared}
    pieces = [
        {
            **jax.device_put(
                jax.tree_util.tree_map(lambda a, i=i: a[..., i * size : (i + 1) * size], full)
            ),
            **whole,
        }
        for i in range(m)
    ]
    return pieces, n


def priors_once(base, m):
    """The fit's base for each of m chunks: the priors (``base["prior"]``) weigh only in the first,
    so that each counts once in the sum."""
    prior = base["prior"]
    quiet = {**base, "prior": {**prior, "weight": jnp.zeros_like(prior["weight"])}}
    return [base] + [quiet] * (m - 1)


def summed(evaluate_chunk, pieces, n, bases=None):
    """Z -> ((H, g, cost), (r, J^T, aux)) over all rows, from ``evaluate_chunk(Z, chunk)``, or
    ``evaluate_chunk(Z, base, chunk)`` with each chunk's base from ``priors_once`` (one compiled
    evaluation, ``fitting._compile.programs._evaluate_starts``), at every chunk of ``row_chunks``;
    the chunks are dispatched together and fetched at the end. With bases, the residuals and J^T
    end with the priors' leaf."""
    priors = bases is not None
    arguments = list(zip(bases, pieces)) if priors else [(d,) for d in pieces]

    def evaluate_at(Z):
        outs = jax.device_get([evaluate_chunk(Z, *a) for a in arguments])
        H, g, cost = (sum(o[0][i] for o in outs) for i in range(3))
        r, T, aux = (in_row_order([o[1][i] for o in outs], n, priors and i < 2) for i in range(3))
        return (H, g, cost), (r, T, aux)

    return evaluate_at


def in_row_order(parts, n, priors_last):
    """One part of the evaluations' ends (the residuals, J^T or the report rows: pytrees whose
    leaves end in the chunk's rows) from every chunk, in row order and without the padding. With
    ``priors_last`` the part is a tuple whose last leaf is the priors' (the first chunk's)."""

    def join(*leaves):
        return np.concatenate(leaves, axis=-1)[..., :n]

    if not priors_last:
        return jax.tree_util.tree_map(join, *parts)
    rows = jax.tree_util.tree_map(join, *[p[:-1] for p in parts])
    return tuple(rows) + (parts[0][-1],)
