"""cvsjax.solve.jitcache: a function exported once is loaded by a later instance (as a fresh
process would), with the same numbers; a new static value or shape is a new key; a
function that cannot be exported runs jitted, with a marker; a damaged file is exported
again; with no cache folder it is the plain jitted function. Small functions, seconds."""

import sys
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvsjax.solve import jitcache


class _Tree(eqx.Module):
    x: jax.Array
    mode: str = eqx.field(static=True)


def _f(tree, y, scale, *, power):
    """A pytree in and out, a static field, a traced Python float and a static argument."""
    out = tree.x**power * scale + jnp.sum(y)
    return _Tree(out, tree.mode), {"n": jnp.sum(out), "mode_len": len(tree.mode)}


def _make(name="f"):
    return jitcache.cached_jit(_f, name=name, static_argnames=("power",))


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(jitcache, "folder", lambda: str(tmp_path))
    return tmp_path


def test_exported_once_then_loaded_with_the_same_numbers(folder):
    tree, y = _Tree(jnp.linspace(0.0, 1.0, 5), "a"), np.arange(3.0)
    first = _make()
    a = first(tree, y, 2.0, power=3)
    assert (first.hits, first.misses) == (0, 1)
    assert len(list(folder.glob("f-*.bin"))) == 1
    fresh = _make()  # a new process's instance: nothing in memory
    b = fresh(tree, y, 2.0, power=3)
    assert (fresh.hits, fresh.misses) == (1, 0)
    assert isinstance(b[0], _Tree) and b[0].mode == "a" and b[1]["mode_len"] == 1
    assert np.array_equal(a[0].x, b[0].x) and a[1]["n"] == b[1]["n"]
    plain = jax.jit(_f, static_argnames=("power",))(tree, y, 2.0, power=3)
    assert np.array_equal(plain[0].x, b[0].x)
    size = fresh._cache_size()
    fresh(tree, y, 5.0, power=3)  # a new traced value: the same configuration
    assert (fresh.hits, fresh.misses, fresh._cache_size()) == (1, 0, size)


def test_a_new_static_value_or_shape_is_a_new_key(folder):
    c = _make()
    c(_Tree(jnp.ones(5), "a"), np.ones(3), 1.0, power=2)
    c(_Tree(jnp.ones(5), "b"), np.ones(3), 1.0, power=2)
    c(_Tree(jnp.ones(5), "a"), np.ones(3), 1.0, power=3)
    c(_Tree(jnp.ones(6), "a"), np.ones(3), 1.0, power=2)
    assert c.misses == 4 and len(list(folder.glob("f-*.bin"))) == 4


def _with_callback(x):
    y = jax.pure_callback(np.sin, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
    return y + 1.0


def test_a_function_that_cannot_be_exported_runs_jitted_with_a_marker(folder):
    x = jnp.linspace(0.0, 1.0, 4)
    c = jitcache.cached_jit(_with_callback, name="cb")
    a = c(x)
    assert (c.misses, c.unexportable) == (0, 1)
    (marker,) = folder.glob("cb-*.jit")
    assert "callback" in marker.read_text()
    again = jitcache.cached_jit(_with_callback, name="cb")
    assert np.array_equal(again(x), a) and again.unexportable == 1
    assert np.allclose(a, np.sin(np.asarray(x)) + 1.0)


def test_without_a_cache_folder_it_is_the_plain_jitted_function(monkeypatch):
    monkeypatch.setattr(jitcache, "folder", lambda: None)
    c = _make()
    size = c.jitted._cache_size()
    c(_Tree(jnp.ones(7), "a"), np.ones(1), 1.0, power=2)
    assert (c.hits, c.misses, c.jitted._cache_size()) == (0, 0, size + 1)


def test_a_damaged_file_is_exported_again(folder, capsys):
    tree, y = _Tree(jnp.ones(3), "a"), np.ones(2)
    a = _make()(tree, y, 1.0, power=2)
    (path,) = folder.glob("f-*.bin")
    path.write_bytes(b"not a pickle")
    again = _make()
    b = again(tree, y, 1.0, power=2)
    assert (again.hits, again.misses) == (0, 1) and "ignoring" in capsys.readouterr().err
    assert np.array_equal(a[0].x, b[0].x) and _make()(tree, y, 1.0, power=2)[1]["n"] == b[1]["n"]


def test_the_key_hashes_the_source_of_every_subpackage(tmp_path, monkeypatch):
    """The source hash covers the .py files of a package's subfolders (cvsjax's modules live
    in subpackages): a change in one is a new key."""
    package = tmp_path / "hashed"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "module.py").write_text("X = 1\n")
    fake = types.ModuleType("hashed")
    fake.__file__ = str(package / "__init__.py")
    monkeypatch.setitem(sys.modules, "hashed", fake)
    before = jitcache._source_hash.__wrapped__(("hashed",))
    (package / "sub" / "module.py").write_text("X = 2\n")
    assert jitcache._source_hash.__wrapped__(("hashed",)) != before
