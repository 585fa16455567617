"""Posteriors of fitted parameters: NUTS (`nuts`) on the fit's likelihood and the priors
(`posterior`), the posterior along one parameter without sampling (`along_axis`), and their
figures (`posterior_plots`). docs/posterior.md."""

__all__ = ["along_axis", "nuts", "posterior", "posterior_plots"]
