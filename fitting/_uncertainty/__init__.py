"""What the data determine at the optimum: the Gauss-Newton covariance, identifiability and the
determined combinations."""
