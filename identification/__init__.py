"""Identification on top of cvsjax: synthetic patients (`synth`), fits of parameters to
measured curves and scalar observations (`fit`, `cohort_fit`; built on `problem`,
`levenberg_marquardt`, `runners`, `uncertainty` and `results`), identifiability, cohorts,
sensitivity studies and the paper-constants study (`paper_study`)."""
