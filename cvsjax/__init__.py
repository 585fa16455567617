"""cvsjax: a differentiable JAX model of the cardiovascular system with mitral valve dynamics.

Smith et al. 2004 closed loop with the Paeme et al. 2011 mitral aperture; see docs/model.md.

`import cvsjax` loads no JAX: the public names below (`cvsjax.simulate`, `cvsjax.preset`,
...) are loaded, all together, on first use, so that the command line builds its parser
and answers `--help` without JAX. float64 holds throughout all the same: set now when
JAX is already loaded, else through JAX's `JAX_ENABLE_X64` switch, which it reads when it
loads (before any array exists).
"""

import os as _os
import sys as _sys
import types as _types
from typing import TYPE_CHECKING


def _version() -> str:
    """The installed distribution's version; in a source tree that is not installed, the
    version its pyproject.toml declares."""
    from importlib import metadata

    try:
        return metadata.version("cvsjax")
    except metadata.PackageNotFoundError:
        pass
    try:
        import tomllib

        root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
        with open(_os.path.join(root, "pyproject.toml"), "rb") as f:
            project = tomllib.load(f)["project"]
        if project.get("name") == "cvsjax":
            return str(project["version"])
    except (OSError, KeyError, ValueError):
        pass
    return "0+unknown"


__version__: str = _version()

if "jax" in _sys.modules:
    _sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    _os.environ["JAX_ENABLE_X64"] = "1"

# public name -> the submodule that defines it (imported in this order, as before)
# fmt: off
_EXPORTS = {
    "metrics": ("METRIC_NAMES", "METRIC_UNITS", "metric_names", "metrics"),
    "model": ("SIGNAL_NAMES", "SIGNAL_UNITS", "STATE_NAMES"),
    "parameters": ("NAMES", "PRESETS", "UNITS", "Parameters", "initial_state", "load_json",
                   "preset", "save_json", "with_values"),
    "results": ("RESULTS",),
    "simulate": ("Solution", "simulate"),
    "smoothing": ("Smoothing",),
    "solver": ("Kvaerno5", "Rodas4"),
    "steady": ("SteadyState", "steady_beat", "steady_state"),
}
# fmt: on
_PUBLIC = frozenset(n for names in _EXPORTS.values() for n in names)
__all__ = sorted(_PUBLIC) + ["__version__"]


def _load() -> None:
    import importlib

    import jax

    jax.config.update("jax_enable_x64", True)
    namespace = globals()
    for module, names in _EXPORTS.items():
        mod = importlib.import_module(f"{__name__}.{module}")
        for name in names:
            namespace[name] = getattr(mod, name)


class _Package(_types.ModuleType):
    def __getattr__(self, name):  # only for a name not (yet) in the namespace
        if name in _PUBLIC:
            _load()
            return self.__dict__[name]
        raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")

    def __setattr__(self, name, value):
        # Importing a submodule binds it on its package: `cvsjax.metrics` and
        # `cvsjax.simulate` stay the functions, as they are named in the submodules.
        if name in _PUBLIC and isinstance(value, _types.ModuleType):
            return
        super().__setattr__(name, value)

    def __dir__(self):
        return sorted(set(super().__dir__()) | _PUBLIC)


_sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:
    from .metrics import METRIC_NAMES as METRIC_NAMES
    from .metrics import METRIC_UNITS as METRIC_UNITS
    from .metrics import metric_names as metric_names
    from .metrics import metrics as metrics
    from .model import SIGNAL_NAMES as SIGNAL_NAMES
    from .model import SIGNAL_UNITS as SIGNAL_UNITS
    from .model import STATE_NAMES as STATE_NAMES
    from .parameters import NAMES as NAMES
    from .parameters import PRESETS as PRESETS
    from .parameters import UNITS as UNITS
    from .parameters import Parameters as Parameters
    from .parameters import initial_state as initial_state
    from .parameters import load_json as load_json
    from .parameters import preset as preset
    from .parameters import save_json as save_json
    from .parameters import with_values as with_values
    from .results import RESULTS as RESULTS
    from .simulate import Solution as Solution
    from .simulate import simulate as simulate
    from .smoothing import Smoothing as Smoothing
    from .solver import Kvaerno5 as Kvaerno5
    from .solver import Rodas4 as Rodas4
    from .steady import SteadyState as SteadyState
    from .steady import steady_beat as steady_beat
    from .steady import steady_state as steady_state
