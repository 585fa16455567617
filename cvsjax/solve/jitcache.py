"""Traced functions kept on disk, so that a fresh process neither traces nor lowers them.

JAX's persistent compilation cache keeps compiled executables, but every process still
traces and lowers each jitted function before it can look one up: for the fit's Jacobian
(forward mode through the steady state) that is most of a warm run. `cached_jit` wraps
a function like `jax.jit` (or `equinox.filter_jit`) and keeps its lowered StableHLO
(`jax.export`, pickled) beside the compilation cache, in `<cache>/cvsjax-export`: a later
process with the same key loads it and compiles it, which the compilation cache answers.

The key is the function's name, the call's pytree structure, its static values and the
shapes and dtypes of its arrays, the JAX configuration, the versions of JAX and of the
libraries that trace, and a hash of the source of cvsjax and of the calling package: an
edit to the code is a new key. Every call goes through the exported function, the first
one of a configuration included, so a run computes the same numbers whether it traced or
loaded. A configuration that cannot be exported (the exact law on Kvaerno5: diffrax's checks
are host callbacks) leaves a `.jit` marker saying why, and is traced in every process, once. With
the compilation cache off (`CVSJAX_CACHE_DIR=off`), under an outer trace, or for a call
it cannot key (a static value without a stable repr) it is the plain jitted function.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import os
import pickle
import sys

import equinox as eqx
import jax
import numpy as np
from equinox._module._flatten import MISSING

from ..files import atomic_write

FOLDER = "cvsjax-export"
"""Subfolder of JAX's compilation cache folder that holds the exported functions."""
_FORMAT = 1
_LIBRARIES = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix", "numpy")
_UNKEYED_CONFIG = ("cache", "log", "explain", "platforms")


def folder() -> str | None:
    """Where exported functions are kept: `<jax_compilation_cache_dir>/cvsjax-export`, or
    None when the compilation cache is off (then nothing is exported)."""
    base = jax.config.jax_compilation_cache_dir
    if not base or not jax.config.jax_enable_compilation_cache:
        return None
    return os.path.join(base, FOLDER)


@functools.cache
def _source_hash(packages: tuple[str, ...]) -> str:
    """sha256 of every .py file of the named packages (path and bytes), in sorted order."""
    h = hashlib.sha256()
    for name in packages:
        root = os.path.dirname(os.path.abspath(sys.modules[name].__file__))
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for f in sorted(filenames):
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    h.update(os.path.relpath(path, root).encode())
                    with open(path, "rb") as fh:
                        h.update(fh.read())
    return h.hexdigest()


def _context(packages: tuple[str, ...]) -> str:
    """What besides the call decides the traced function: libraries, configuration, device."""
    versions = [(n, getattr(sys.modules.get(n), "__version__", None)) for n in _LIBRARIES]
    config = sorted((k, repr(v)) for k, v in jax.config.values.items()
                    if not any(w in k for w in _UNKEYED_CONFIG))  # fmt: skip
    device = jax.devices()[0]
    return repr((_FORMAT, versions, config, device.platform, device.device_kind,
                 jax.device_count(), _source_hash(packages)))  # fmt: skip


class _Pickler(pickle.Pickler):
    # equinox's MISSING is a singleton that its unflatten tests by identity
    def persistent_id(self, obj):
        return "eqx.MISSING" if obj is MISSING else None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid == "eqx.MISSING":
            return MISSING
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def _dumps(obj) -> bytes:
    buf = io.BytesIO()
    _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


def _loads(data: bytes):
    return _Unpickler(io.BytesIO(data)).load()


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


class _Entry:
    """One configuration's compiled call (`call`, jitted: of the dynamic leaves to the array
    outputs) and how to rebuild its outputs; `box` when a trace sets them (`_flat`)."""

    def __init__(self, call, out_tree=None, out_static=None, box=None):
        self.call, self.box = call, box
        self.out_tree, self.out_static = out_tree, out_static

    @classmethod
    def exported(cls, name, exported, out_tree, out_static):
        def call(*dynamic):
            return exported.call(*dynamic)

        call.__name__ = call.__qualname__ = name.replace("-", "_")  # JAX's logs name it
        return cls(jax.jit(call), out_tree, out_static)

    def __call__(self, dynamic):
        it = iter(self.call(*dynamic))
        if self.box is not None:  # set by the trace (`CachedJit._flat`)
            self.out_tree, self.out_static = self.box["tree"], self.box["static"]
        leaves = [next(it) if s is None else s[0] for s in self.out_static]
        return jax.tree.unflatten(self.out_tree, leaves)


class CachedJit:
    """`fn` compiled as `jax.jit(fn, static_argnames)` would (or `equinox.filter_jit` with
    `filter=True`: every leaf that is not an array is static), traced once per key and
    process, its export kept on disk (module docstring). `name` names the function in the
    key and the file: unique per function (a vmapped one: per axes). `packages`: the
    packages whose source is hashed into the key besides cvsjax. Counters for tests, per
    configuration this process met: `hits` loaded from disk, `misses` exported and
    stored, `unexportable` traced each process (a `.jit` marker on disk says why)."""

    def __init__(self, fn, *, name, static_argnames=(), filter=False, packages=("cvsjax",)):
        self.fn, self.filter, self.name = fn, filter, name
        self.static_argnames = tuple(static_argnames)
        self.packages = tuple(dict.fromkeys(("cvsjax", *packages)))
        self.jitted = (eqx.filter_jit(fn) if filter
                       else jax.jit(fn, static_argnames=self.static_argnames))  # fmt: skip
        self.entries: dict[str, _Entry] = {}
        self.hits = self.misses = self.unexportable = 0
        self.__wrapped__, self.__doc__ = fn, getattr(fn, "__doc__", None)
        _ALL.append(self)

    def _cache_size(self) -> int:
        """Compiled configurations in this process (exported and plain)."""
        return len(self.entries) + self.jitted._cache_size()

    def __call__(self, *args, **kwargs):
        where = folder()
        if where is None:
            return self.jitted(*args, **kwargs)
        static = {k: kwargs.pop(k) for k in self.static_argnames if k in kwargs}
        leaves, treedef = jax.tree.flatten((args, kwargs))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self.jitted(*args, **kwargs, **static)
        dynamic_at = [_is_array(x) or (not self.filter and isinstance(x, (bool, int, float)))
                      for x in leaves]  # fmt: skip
        dynamic = [x for x, d in zip(leaves, dynamic_at) if d]
        avals = [jax.api_util.shaped_abstractify(x) for x in dynamic]
        fixed = [None if d else x for x, d in zip(leaves, dynamic_at)]
        with np.printoptions(threshold=sys.maxsize, floatmode="unique"):  # arrays in full
            described = repr((self.name, str(treedef), fixed, sorted(static.items()),
                              [(a.shape, str(a.dtype), a.weak_type) for a in avals]))  # fmt: skip
        if " at 0x" in described:  # a static value without a stable repr: no key
            return self.jitted(*args, **kwargs, **static)
        key = hashlib.sha256((described + _context(self.packages)).encode()).hexdigest()
        entry = self.entries.get(key)
        if entry is None:
            path = os.path.join(where, f"{self.name}-{key[:32]}")
            entry = self._load(path)
            if entry is None:
                entry = self._export(path, treedef, fixed, static, avals)
            self.entries[key] = entry
        return entry(dynamic)

    def _flat(self, treedef, fixed, static, box):
        """`fn` as a function of the dynamic leaves to its array outputs; a trace records
        the output's structure and its other leaves in `box`."""

        def flat(*dynamic):
            it = iter(dynamic)
            leaves = [next(it) if x is None else x for x in fixed]
            args, kwargs = jax.tree.unflatten(treedef, leaves)
            out_leaves, box["tree"] = jax.tree.flatten(self.fn(*args, **kwargs, **static))
            box["static"] = [None if _is_array(x) or isinstance(x, jax.core.Tracer) else (x,)
                             for x in out_leaves]  # fmt: skip
            return [x for x, s in zip(out_leaves, box["static"]) if s is None]

        flat.__name__ = flat.__qualname__ = self.name.replace("-", "_")
        return flat

    def _load(self, path) -> _Entry | None:
        try:
            with open(path + ".bin", "rb") as f:
                stored = _loads(f.read())
        except FileNotFoundError:
            return None
        except Exception as err:  # a damaged or foreign file: export again over it
            sys.stderr.write(f"cvsjax: ignoring {path}.bin: {type(err).__name__}: {err}\n")
            return None
        self.hits += 1
        return _Entry.exported(self.name, stored["exported"], stored["out_tree"],
                               stored["out_static"])  # fmt: skip

    def _export(self, path, treedef, fixed, static, avals) -> _Entry:
        box: dict = {}
        jitted = jax.jit(self._flat(treedef, fixed, static, box))
        plain = _Entry(jitted, box=box)
        if os.path.exists(path + ".jit"):  # known not to export: trace as the first time
            self.unexportable += 1
            return plain
        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        try:
            exported = jax.export.export(jitted)(*specs)
            # pickled (the dataclass less its VJP closure): jax.export's own serialize()
            # needs the flatbuffers package, and the key pins the JAX version anyway
            exported = dataclasses.replace(exported, _get_vjp=None)
            data = _dumps({"exported": exported, "out_tree": box["tree"],
                           "out_static": box["static"]})  # fmt: skip
            again = _loads(data)
            if again["out_tree"] != box["tree"]:
                raise ValueError("the output's structure does not survive pickling")
        except Exception as err:
            # not exportable (diffrax's events have host callbacks): the flat function
            # jitted, whose trace the attempt cached, in this process and every later one
            self.unexportable += 1
            _write(path + ".jit", f"{type(err).__name__}: {err}\n".encode())
            return plain
        _write(path + ".bin", data)
        self.misses += 1
        return _Entry.exported(self.name, again["exported"], again["out_tree"],
                               again["out_static"])  # fmt: skip


_ALL: list[CachedJit] = []


def stats() -> dict[str, dict[str, int]]:
    """name -> {"hits", "misses", "unexportable"} of every `CachedJit` this process made
    (the configurations each loaded, exported, traced without export; for tests)."""
    out: dict[str, dict[str, int]] = {}
    for c in _ALL:
        got = out.setdefault(c.name, {"hits": 0, "misses": 0, "unexportable": 0})
        for k in got:
            got[k] += getattr(c, k)
    return out


def _write(path, data: bytes) -> None:
    """Write `data` to `path` atomically; a read-only cache folder is no error (this
    process still runs what it would have stored)."""

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(data)

    try:
        atomic_write(path, write)
    except OSError:
        pass


def cached_jit(fn=None, **options):
    """`CachedJit(fn, **options)`, also as a decorator with options."""
    if fn is None:
        return functools.partial(cached_jit, **options)
    return CachedJit(fn, **options)


__all__ = ["FOLDER", "folder", "CachedJit", "stats", "cached_jit"]
