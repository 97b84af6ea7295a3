"""Rate-dependent material models: their parameterization, fit, bootstrap, plot and comparison, and
the frequency sweep."""
