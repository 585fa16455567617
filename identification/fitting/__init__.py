"""Fits of parameters to measured curves and scalar observations: one patient (`fit`) or a
cohort (`cohort_fit`), built on the residuals and their Jacobian (`problem`), a measured
patient's beats arranged for the fit (`recording`), Levenberg-Marquardt
(`levenberg_marquardt`; the other optimizers: `_optimizers`), the fit's intervals and
residual checks (`uncertainty`) and how a fit stops (`results`). docs/fitting.md."""

__all__ = ["cohort_fit", "fit", "levenberg_marquardt", "problem", "recording", "results",
           "uncertainty"]  # fmt: skip
