"""What a simulation is held against and drawn as: the numbers Paeme et al. 2011 report
(`paper`), the calibration targets of a healthy adult (`targets`, docs/calibration.md), and
figures drawn without pyplot's global state (`plotting`)."""

__all__ = ["paper", "plotting", "targets"]
