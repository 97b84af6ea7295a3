"""The fit's problem: the impacts and scenes read from CSV and JSON, the parameterization onto the
validity domain, priors, held parameters, the model's reach and the weighted residuals."""
