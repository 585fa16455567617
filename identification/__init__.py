"""Identification on top of cvsjax: fits of parameters to measured curves and scalar
observations (`fitting`), posteriors (`bayes`), studies built on the model and the fits
(`studies`: cohorts, sensitivity, identifiability, synthetic patients, the paper's
constants), the parameter distributions that sweeps and priors share (`distributions`),
and the command line's identification commands (`cli`)."""

__all__ = ["bayes", "cli", "distributions", "fitting", "studies"]
