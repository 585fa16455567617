"""Layering: identification is built on cvsjax and never the other way round, and each
package's subpackages are layered (the import-linter contracts of pyproject.toml);
identification uses only the public names of the modules it imports, and of cvsjax only the
extension API of docs/api.md, which every module's `__all__` declares (read from the source
with `ast`; no JAX, a second or two)."""

import ast
import glob
import importlib
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("cvsjax", "identification")
PRIVATE_MODULES_ALLOWED: set[str] = set()  # none: what identification needs is public


def test_cvsjax_never_imports_identification():
    code = "import sys; from importlinter.cli import lint_imports_command; lint_imports_command()"
    run = subprocess.run([sys.executable, "-c", code, "--no-cache", "--no-logo"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr


def _package_of(path):
    """The dotted package that holds the file `path` (its folders from the last one named as
    one of PACKAGES)."""
    folders = os.path.normpath(os.path.dirname(path)).split(os.sep)
    start = max(i for i, f in enumerate(folders) if f in PACKAGES)
    return folders[start:]


def _imports(path):
    """(line, module, name) of each import of `path`: name is None for `import module`;
    a relative module is made absolute."""
    package = _package_of(path)
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([module] if module else []))
            for alias in node.names:
                yield node.lineno, module, alias.name


def _private(name):
    return name.startswith("_") and not name.endswith("__")


def _violations(path):
    """(package, message) of each import in `path` of a private module (`import cvsjax._x`,
    `from cvsjax._x import y`, `from cvsjax import _x`) by a module beside which it does not
    stand,
    or of a private name of a module (`from identification.fitting.fit import _y`,
    `from .fit import _y`), package being the imported one."""
    here = os.path.relpath(path, ROOT)
    importer = ".".join(_package_of(path))
    out = []
    for line, module, name in _imports(path):
        dotted = module.split(".")
        if dotted[0] not in PACKAGES:
            continue
        package = os.path.join(ROOT, *dotted, "__init__.py")
        if name is not None and (len(dotted) == 1 or os.path.exists(package)):
            # from a package: a module or a name
            dotted, name = dotted + [name], None
        for i in range(1, len(dotted)):
            prefix = ".".join(dotted[: i + 1])
            holder = ".".join(dotted[:i])
            if _private(dotted[i]) and importer != holder and prefix not in PRIVATE_MODULES_ALLOWED:
                out.append((dotted[0], f"{here}:{line}: private module {prefix}"))
                break
        if name is not None and _private(name):
            out.append((dotted[0], f"{here}:{line}: from {module} import {name}"))
    return out


def _sources(package):
    return sorted(glob.glob(os.path.join(ROOT, package, "**", "*.py"), recursive=True))


FILES = _sources("identification")


def test_identification_uses_no_private_module_or_name_of_cvsjax():
    found = [v for path in FILES for package, v in _violations(path) if package == "cvsjax"]
    assert not found, "\n".join(found)


def test_identification_modules_use_no_private_name_of_each_other():
    found = [v for path in FILES for package, v in _violations(path) if package != "cvsjax"]
    assert not found, "\n".join(found)


DEPENDENCY_PRIVATES_ALLOWED = {"equinox._module._flatten.MISSING"}
"""equinox's unflatten tests its field sentinel by identity and exports no public name for it:
the exported functions' pickled tree definitions need that very object
(`cvsjax.solve.jitcache`)."""


def _dependency_privates(path):
    """Each import in `path` of a dependency's private module or name (`from jax._src import
    x`, `from numba.core import _y`) but those of `DEPENDENCY_PRIVATES_ALLOWED`."""
    here = os.path.relpath(path, ROOT)
    out = []
    for line, module, name in _imports(path):
        if module.split(".")[0] in PACKAGES:
            continue
        parts = module.split(".") + ([name] if name else [])
        dotted = ".".join(parts)
        if any(_private(p) for p in parts) and dotted not in DEPENDENCY_PRIVATES_ALLOWED:
            out.append(f"{here}:{line}: {dotted}")
    return out


def test_no_dependency_private_is_imported():
    found = [v for p in _sources("cvsjax") + FILES for v in _dependency_privates(p)]
    assert not found, "\n".join(found)


def test_the_checks_see_what_they_forbid(tmp_path):
    bad = tmp_path / "identification" / "fitting" / "bad.py"
    bad.parent.mkdir(parents=True)
    bad.write_text(
        "import cvsjax._secret\nfrom cvsjax import _secret\nfrom cvsjax._io import atomic_write\n"
        "from cvsjax.fit import _helper\nfrom .fit import _lm, fit\n"
        "from cvsjax import __version__\nimport numpy._core\nfrom identification._x.y import z\n"
        "from ._optimizers import run\nfrom ..bayes._nuts import sample\n"
        "from identification.fitting import _optimizers\n"
    )
    found = [(package, v.rsplit("bad.py:", 1)[1]) for package, v in _violations(str(bad))]
    assert sorted(found) == sorted([
        ("cvsjax", "1: private module cvsjax._secret"),
        ("cvsjax", "2: private module cvsjax._secret"),
        ("cvsjax", "3: private module cvsjax._io"),
        ("cvsjax", "4: from cvsjax.fit import _helper"),
        ("identification", "5: from identification.fitting.fit import _lm"),
        ("identification", "8: private module identification._x"),
        ("identification", "10: private module identification.bayes._nuts"),
    ])  # fmt: skip
    found = [v.rsplit("bad.py:", 1)[1] for v in _dependency_privates(str(bad))]
    assert found == ["7: numpy._core"]


def _extension_api():
    """module -> names of the extension API, from the block in docs/api.md."""
    text = open(os.path.join(ROOT, "docs", "api.md")).read()
    block = text.split("<!-- extension-api -->", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    api = {}
    for line in block.strip().splitlines():
        module, _, names = line.partition(":")
        api[module.strip()] = set(names.split())
    return api


def _cvsjax_uses(path):
    """(line, module, name) of every cvsjax name `path` uses: imported from a cvsjax module,
    or read as an attribute of the package (`cvsjax.preset`)."""
    for line, module, name in _imports(path):
        if module.split(".")[0] == "cvsjax" and name is not None:
            yield line, module, name
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id == "cvsjax"):  # fmt: skip
            yield node.lineno, "cvsjax", node.attr


def test_identification_uses_only_the_extension_api():
    api = _extension_api()
    found = [f"{os.path.relpath(path, ROOT)}:{line}: {module}.{name} is not in the extension "
             "API (docs/api.md)" for path in FILES for line, module, name in _cvsjax_uses(path)
             if name not in api.get(module, ())]  # fmt: skip
    assert not found, "\n".join(found)
    assert "steady_state" in api.get("cvsjax.solve.steady", ())  # the block read


def _module_name(path):
    """The dotted module of a source file (a package's `__init__.py`: the package)."""
    parts = os.path.relpath(path, ROOT)[: -len(".py")].split(os.sep)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


PUBLIC_MODULES = {
    _module_name(path): path
    for package in PACKAGES
    for path in _sources(package)
    if not any(_private(part) for part in _module_name(path).split("."))
}
"""Every public module of both packages (no part of its dotted name private), with its file."""


def _bound(body):
    """The names a module's top-level statements bind (also inside `if` and `try`)."""
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            yield node.name
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                yield from (n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            yield from ((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.If, ast.Try)):
            for block in (node.body, node.orelse, getattr(node, "finalbody", [])):
                yield from _bound(block)
            for handler in getattr(node, "handlers", []):
                yield from _bound(handler.body)


def _declared(module):
    """`module`'s `__all__` (None: it has none): a literal list, read with `ast`; one that is
    computed (the top package's) read from the module, imported (`import cvsjax` loads no
    JAX)."""
    tree = ast.parse(open(PUBLIC_MODULES[module]).read())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            try:
                return list(ast.literal_eval(node.value))
            except ValueError:
                return list(importlib.import_module(module).__all__)
    return None


def test_every_public_module_declares_its_names():
    missing = sorted(m for m in PUBLIC_MODULES if _declared(m) is None)
    assert not missing, "public modules without __all__: " + ", ".join(missing)


def test_each_name_of_an_all_is_there():
    """Each name an `__all__` lists is bound in its module or, in a package, is a module."""
    found = []
    for module, path in PUBLIC_MODULES.items():
        bound = set(_bound(ast.parse(open(path).read()).body))
        if path.endswith("__init__.py"):
            folder = os.path.dirname(path)
            bound |= {n[: -len(".py")] if n.endswith(".py") else n for n in os.listdir(folder)}
        found += [f"{module}.{name}" for name in _declared(module) or () if name not in bound]
    assert not found, "in __all__ but not in the module: " + ", ".join(found)


def test_the_extension_api_is_in_each_modules_all():
    """Every module that docs/api.md's extension API names exists and lists its names."""
    api = _extension_api()
    unknown = sorted(set(api) - set(PUBLIC_MODULES))
    assert not unknown, f"docs/api.md names modules that are not public modules: {unknown}"
    found = [f"{module}.{name}" for module, names in api.items()
             for name in sorted(names - set(_declared(module)))]  # fmt: skip
    assert not found, "in the extension API (docs/api.md) but not in __all__: " + ", ".join(found)


COMPONENT_NAMES = r"""["'](aperture|heaviside|smith|mynard|active)["']"""
COMPARISON = re.compile(rf"(==|!=)\s*{COMPONENT_NAMES}|{COMPONENT_NAMES}\s*(==|!=)|"
                        rf"{COMPONENT_NAMES}\s+if\b|\batria\b[\"']?\)?\s*(==|!=)")  # fmt: skip
COMPONENT_MODULES = ("cvsjax/model/valves/", "cvsjax/model/chambers/")
"""Where a valve law's or a chamber group's name may be compared: its own module (the tests'
independent reference implementation and the tests themselves name them as users do)."""


def test_components_are_asked_not_named():
    """Outside the valve-law and chamber-group modules, no code compares a law's or a
    group's name (or the `atria` option): it asks the component
    (`cvsjax.model.valves.law_of(params, valve)`, `cvsjax.model.chambers.chambers_of(params)`
    and their facts)."""
    hits = []
    for folder in ("cvsjax", "identification", "benchmarks"):
        for path in sorted(glob.glob(os.path.join(ROOT, folder, "**", "*.py"), recursive=True)):
            here = os.path.relpath(path, ROOT)
            if here.startswith(COMPONENT_MODULES):
                continue
            for k, line in enumerate(open(path), 1):
                if COMPARISON.search(line.split("#")[0]):
                    hits.append(f"{here}:{k}: {line.strip()}")
    assert not hits, "a component compared by name:\n" + "\n".join(hits)
