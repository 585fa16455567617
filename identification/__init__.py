"""Fitting and studies built on cvsjax (grows with the identification issues)."""
