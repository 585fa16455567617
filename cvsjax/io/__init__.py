"""Measurements in and out (docs/data.md): curves as CSV with their sidecars (`data`), the
beats of a recording (`beats`: R peaks, upstrokes, the RR rule), WFDB records (`records`),
and a patient's recordings gathered by a manifest (`patient`)."""

__all__ = ["beats", "data", "patient", "records"]
