"""benchmarks/RESULTS.md is shared by several benchmarks: each owns one marked section."""

from __future__ import annotations

import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from cvsjax.files import atomic_write_text  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "RESULTS.md")
ORDER = (
    "targets",
    "run",
    "house",
    "steady_state",
    "native",
    "model_family",
    "profile",
    "fit",
    "gradients",
    "posterior",
    "coverage",
    "cohort",
    "record",
    "record_coverage",
    "record_coverage_run_in",
    "structure_null",
    "lm_noise_floor",
)


def update_section(name: str, text: str, path: str = RESULTS) -> None:
    """Replace (or add, in `ORDER`) the section `name` of `path`, atomically."""
    old = open(path).read() if os.path.exists(path) else ""
    sections = dict(re.findall(r"<!-- section:(\w+) -->\n(.*?)<!-- /section:\1 -->\n", old, re.S))
    if old and not sections:  # a file without markers is one section: the steady state's
        sections["steady_state"] = old
    sections[name] = text.rstrip("\n") + "\n"
    names = [n for n in ORDER if n in sections] + [n for n in sections if n not in ORDER]
    body = "\n".join(f"<!-- section:{n} -->\n{sections[n]}<!-- /section:{n} -->\n" for n in names)
    atomic_write_text(path, body)
