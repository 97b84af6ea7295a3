"""Error bars: the covariance at the optimum, what the data and priors determine, the bootstrap and
the posterior."""
