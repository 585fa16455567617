"""Identification on top of cvsjax: synthetic patients (`synth`), fits of parameters to
measured curves and scalar observations (`fit`), and the paper-constants study
(`paper_study`). Cohorts and sensitivity studies come with issue 5."""
