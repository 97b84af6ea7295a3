"""What a fit found and how far to trust it: ``FitResult``, the goodness of fit, the advice and the
text report."""
