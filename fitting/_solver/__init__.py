"""The fit's local solvers (Levenberg-Marquardt, optax, optimistix) behind one abstract solver, and
the globalization that chooses their starts."""
