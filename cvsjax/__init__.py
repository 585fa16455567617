"""cvsjax: a differentiable JAX model of the cardiovascular system with mitral valve dynamics.

Smith et al. 2004 closed loop with the Paeme et al. 2011 mitral aperture; see docs/model.md.

`import cvsjax` loads no JAX: the public names below (`cvsjax.simulate`, `cvsjax.preset`,
...) are loaded, all together, on first use, so that the command line builds its parser
and answers `--help` without JAX. float64 holds throughout all the same: set now when
JAX is already loaded, else through JAX's `JAX_ENABLE_X64` switch, which it reads when it
loads (before any array exists). So does JAX's persistent compilation cache
(`compilation_cache_dir`, moved or switched off by `CVSJAX_CACHE_DIR`).
"""

import os as _os
import sys as _sys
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

CACHE_ENV = "CVSJAX_CACHE_DIR"
"""Environment variable: where JAX's persistent compilation cache lives (a folder), or
`off` (or empty) to switch it off. Unset: `$XDG_CACHE_HOME/cvsjax/jax` (`~/.cache/cvsjax/jax`).
A `JAX_COMPILATION_CACHE_DIR` the user set wins over both. JAX sets no size limit (its
`jax_compilation_cache_max_size` needs the `filelock` package): the folder can be deleted
at any time."""


def compilation_cache_dir() -> str | None:
    """The folder of JAX's persistent compilation cache as cvsjax sets it, or None (off).

    A fresh process then loads the model's compiled functions from disk instead of
    compiling them again (a second `cvsjax simulate` or `fit`, each its own process). Results do
    not depend on it: a cached executable is the one the compiler would build."""
    chosen = _os.environ.get(CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off") else chosen
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    return _os.path.join(base, "cvsjax", "jax")


ONE_CORE_ENV = "CVSJAX_ONE_CORE"
"""Environment variable: `1` runs the command line's single-solve subcommands on one core
(`pin_to_one_core`): faster solves, slower compilation (measured: the README's fit cold
188 s pinned against 144 s on both cores), so it is off by default."""


def pin_to_one_core() -> int | None:
    """Run this process on one core from now on (`os.sched_setaffinity`): the core it was
    last running on, so that processes started side by side keep to different cores.
    Returns the core, or None where the OS has no affinity. Call it before JAX's backend
    starts (before the first array): XLA sizes its thread pool from the cores the process
    may use then, and a pool sized earlier shares the one core.

    XLA's CPU runtime spreads one small solve over every core it may use and is slower
    for it: its threads keep both cores of this 2-core machine busy (process CPU/wall 1.96)
    for no gain (docs/numerics.md 7). Results are bit-identical. A cohort wants every core
    (`identification.studies.cohort`): do not pin a process that runs one."""
    setaffinity = getattr(_os, "sched_setaffinity", None)
    if setaffinity is None:
        return None
    allowed = sorted(_os.sched_getaffinity(0))
    try:  # field 39 of /proc/self/stat: the CPU this process last ran on
        with open("/proc/self/stat") as f:
            core = int(f.read().rsplit(")", 1)[1].split()[36])
    except (OSError, ValueError, IndexError):
        core = allowed[0]
    core = core if core in allowed else allowed[0]
    setaffinity(0, {core})
    return core


_MIN_COMPILE_TIME = "jax_persistent_cache_min_compile_time_secs"
"""JAX caches only compilations longer than this (1 s by default); cvsjax sets 0 with its
cache, so that the many small functions of a run (post-processing, metrics) load too."""


def _configure_jax() -> None:
    """float64, and the compilation cache: on JAX's config when JAX is already loaded, else
    through the environment variables JAX reads when it loads (before any array exists)."""
    cache = None if "JAX_COMPILATION_CACHE_DIR" in _os.environ else compilation_cache_dir()
    jax = _sys.modules.get("jax")
    if jax is None:
        _os.environ["JAX_ENABLE_X64"] = "1"
        if cache is not None:
            _os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
            _os.environ.setdefault(_MIN_COMPILE_TIME.upper(), "0")
        return
    jax.config.update("jax_enable_x64", True)
    if cache is not None and jax.config.jax_compilation_cache_dir is None:
        jax.config.update("jax_compilation_cache_dir", cache)
        if _MIN_COMPILE_TIME.upper() not in _os.environ:
            jax.config.update(_MIN_COMPILE_TIME, 0.0)


_configure_jax()

# public name -> the module that defines it (the modules imported in this order on first use)
# fmt: off
_EXPORTS = {
    "model.metrics": ("METRIC_NAMES", "METRIC_UNITS", "metric_names", "metrics"),
    "model.equations": ("SIGNAL_NAMES", "SIGNAL_UNITS", "STATE_NAMES"),
    "model.parameters": ("NAMES", "PRESETS", "UNITS", "Parameters", "initial_state",
                         "load_json", "preset", "save_json", "with_values"),
    "solve.results": ("RESULTS",),
    "solve.simulate": ("Solution", "simulate"),
    "model.smoothing": ("Smoothing",),
    "solve.solver": ("Kvaerno5", "NativeRodas4", "Rodas4", "Ros34PW2"),
    "solve.steady": ("SteadyState", "steady_beat", "steady_state"),
}
# fmt: on
_PUBLIC = frozenset(n for names in _EXPORTS.values() for n in names)
__all__ = sorted(_PUBLIC) + ["CACHE_ENV", "ONE_CORE_ENV", "__version__",
                              "compilation_cache_dir", "pin_to_one_core"]  # fmt: skip


def _load() -> None:
    import importlib

    import jax

    jax.config.update("jax_enable_x64", True)
    namespace = globals()
    for module, names in _EXPORTS.items():
        mod = importlib.import_module(f"{__name__}.{module}")
        for name in names:
            namespace[name] = getattr(mod, name)


def __getattr__(name):  # only for a name not (yet) in the namespace
    if name in _PUBLIC:
        _load()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _PUBLIC)


if TYPE_CHECKING:
    from .model.equations import SIGNAL_NAMES as SIGNAL_NAMES
    from .model.equations import SIGNAL_UNITS as SIGNAL_UNITS
    from .model.equations import STATE_NAMES as STATE_NAMES
    from .model.metrics import METRIC_NAMES as METRIC_NAMES
    from .model.metrics import METRIC_UNITS as METRIC_UNITS
    from .model.metrics import metric_names as metric_names
    from .model.metrics import metrics as metrics
    from .model.parameters import NAMES as NAMES
    from .model.parameters import PRESETS as PRESETS
    from .model.parameters import UNITS as UNITS
    from .model.parameters import Parameters as Parameters
    from .model.parameters import initial_state as initial_state
    from .model.parameters import load_json as load_json
    from .model.parameters import preset as preset
    from .model.parameters import save_json as save_json
    from .model.parameters import with_values as with_values
    from .model.smoothing import Smoothing as Smoothing
    from .solve.results import RESULTS as RESULTS
    from .solve.simulate import Solution as Solution
    from .solve.simulate import simulate as simulate
    from .solve.solver import Kvaerno5 as Kvaerno5
    from .solve.solver import NativeRodas4 as NativeRodas4
    from .solve.solver import Rodas4 as Rodas4
    from .solve.solver import Ros34PW2 as Ros34PW2
    from .solve.steady import SteadyState as SteadyState
    from .solve.steady import steady_beat as steady_beat
    from .solve.steady import steady_state as steady_state
