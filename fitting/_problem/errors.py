"""The fitting package's error for bad arguments or data."""

from __future__ import annotations


class FitInputError(ValueError):
    """Arguments or data that no fit can use (a fixed value outside its range, a prior on a fixed
    parameter, a file with nothing to fit): the message names what and why. The command line prints
    it as one line, exit code 2."""
