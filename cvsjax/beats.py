"""Beat times (PLACEHOLDER: the real beat detection lands from the wip/beats branch and
replaces this file; only `Annotations` and the `load_annotations` name are fixed here)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Annotations:
    """Beat annotations of one record: `times` [s] on the record's clock, one `symbols`
    entry each (WFDB beat codes, e.g. 'N'), `path` the file they came from."""

    times: np.ndarray
    symbols: tuple[str, ...]
    path: str = ""


def load_annotations(path) -> Annotations:
    """Beat times from a CSV (not written yet: the beats branch provides it)."""
    raise NotImplementedError("cvsjax.beats.load_annotations comes with the beats branch")
