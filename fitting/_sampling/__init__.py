"""Error bars beyond Gauss-Newton: the bootstrap (resamples, Taylor starts, rounds of vmapped
refits) and the NUTS posterior, both built on the fit; and the intervals they report."""
