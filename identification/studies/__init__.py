"""Studies built on the model and the fits (docs/studies.md): cohorts (`cohort`),
sensitivity (`sensitivity`; Sobol' and Morris estimators: `global_sensitivity`),
identifiability (`identifiability`), synthetic patients (`synthetic`), the unstated
constants of Paeme 2011 (`paper_constants`) and what a measured A wave adds (`a_wave`)."""

__all__ = ["a_wave", "cohort", "global_sensitivity", "identifiability", "paper_constants",
           "sensitivity", "synthetic"]  # fmt: skip
