"""Rate-dependent material models: their parameterisation, fit, bootstrap, plot and comparison, and
the frequency sweep."""
