"""The method variants the fit compiles, by purpose: the compile layer's tuning of a method's
options for the program it goes into. The model's methods know nothing of it: a variant is the same
method with other options, and a method class not listed here (a user's ``AbstractMethod``) is used
as it is."""

from __future__ import annotations

import dataclasses
import enum

import viscoimpact_jax as vi


class Purpose(enum.Enum):
    """What a compiled program does with the method."""

    DERIVATIVES = "programs that differentiate it (jvp, jacfwd): the fit's loss and Jacobians"
    BATCHED_DERIVATIVES = "programs that differentiate it over large batches: bootstrap refits"
    VALUES = "programs of values only: the globalization's grid"
    ONE_RUN = "a program compiled to run once on few rows: the fit's Coulomb check"


# No slip check in a derivative (the fit checks slip once, at its optimum). Similarity's looped
# stages compile 2-5x faster and suit a program compiled once; its unrolled ones run about 6x
# faster, and over large batches pass after pass (the bootstrap) the looped stages' memory traffic
# grows with the batch (each stage reads the whole stage buffer), so there the unrolled ones repay
# their longer compile (docs/fitting.md, "Cost"). Numerical differentiates in forward mode, whose
# programs through the adaptive loop compile in about a third of reverse mode's time.
OPTIONS = {
    vi.ClosedForm: {
        Purpose.DERIVATIVES: dict(slip_check=False),
        Purpose.BATCHED_DERIVATIVES: dict(slip_check=False),
        Purpose.VALUES: {},
        Purpose.ONE_RUN: {},
    },
    vi.Similarity: {
        Purpose.DERIVATIVES: dict(unroll_stages=False, slip_check=False),
        Purpose.BATCHED_DERIVATIVES: dict(unroll_stages=True, slip_check=False),
        Purpose.VALUES: dict(unroll_stages=True),
        Purpose.ONE_RUN: dict(unroll_stages=False),
    },
    vi.Numerical: {
        Purpose.DERIVATIVES: dict(mode="forward", slip_check=False, unroll_stages=False),
        Purpose.BATCHED_DERIVATIVES: dict(mode="forward", slip_check=False, unroll_stages=False),
        Purpose.VALUES: {},
        Purpose.ONE_RUN: dict(unroll_stages=False),
    },
}


def variant(method, purpose: Purpose):
    """``method`` with the options ``OPTIONS`` gives its class for ``purpose`` (itself where its
    class is not listed)."""
    for cls in type(method).__mro__:
        if cls in OPTIONS:
            return dataclasses.replace(method, **OPTIONS[cls][purpose])
    return method


# rows from which a fit's derivative programs take the batched variant: Similarity's looped stages
# read the whole stage buffer at every stage, so on many rows they run far slower than the unrolled
# ones (docs/devdocs/design-log.md, 2026-12-24); below this their shorter compile wins
LARGE_BATCH_ROWS = 1000


def for_derivatives(method, rows: int | None = None):
    """The variant for programs that differentiate the method (``Purpose.DERIVATIVES``); from
    ``LARGE_BATCH_ROWS`` rows, the batched one (``Purpose.BATCHED_DERIVATIVES``)."""
    if rows is not None and rows >= LARGE_BATCH_ROWS:
        return variant(method, Purpose.BATCHED_DERIVATIVES)
    return variant(method, Purpose.DERIVATIVES)


def for_batched_derivatives(method):
    """The variant for derivatives over large batches (``Purpose.BATCHED_DERIVATIVES``)."""
    return variant(method, Purpose.BATCHED_DERIVATIVES)


def for_values(method):
    """The variant for programs of values only (``Purpose.VALUES``)."""
    return variant(method, Purpose.VALUES)


def for_one_run(method, rows: int | None = None):
    """The variant for a program compiled to run once on few rows (``Purpose.ONE_RUN``); from
    ``LARGE_BATCH_ROWS`` rows, the one for values (``Purpose.VALUES``), which runs faster."""
    if rows is not None and rows >= LARGE_BATCH_ROWS:
        return variant(method, Purpose.VALUES)
    return variant(method, Purpose.ONE_RUN)
