"""Solving the model: the integrators (`solver`: Rodas4 and ROS34PW2 of `rosenbrock`,
NativeRodas4 of `native`, diffrax's Kvaerno5), one beat (`integrate`), beats one after
another (`chain`), the periodic steady state (`steady`), `simulate` (the front door), the
outcomes of a run (`results`) and compiled functions kept across processes (`jitcache`)."""

__all__ = ["chain", "integrate", "jitcache", "native", "results", "rosenbrock", "simulate",
           "solver", "steady"]  # fmt: skip
