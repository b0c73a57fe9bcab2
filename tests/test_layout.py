"""The package's layout rules: low-level modules import no estimator, and no module
imports another module's private names."""

import ast
import pathlib

import gem_jax

PACKAGE = pathlib.Path(gem_jax.__file__).parent
# The estimators; every other module is a shared piece below them.
ESTIMATORS = {"_linear", "_constrained", "_refine", "_pipeline", "_robust"}


def _modules():
    """``(dotted name relative to the package, path)`` of every module."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _imports(name, path):
    """``(imported module, imported names)`` of each relative import of a module,
    the module as a dotted name relative to the package."""
    here = name.split(".") if path.name != "__init__.py" else name.split(".") + ["x"]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = here[: len(here) - node.level]
            mod = ".".join([*base, node.module] if node.module else base)
            yield mod, [a.name for a in node.names]


def _is_module(dotted):
    p = PACKAGE.joinpath(*dotted.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def test_no_module_imports_private_names_of_another():
    bad = []
    for name, path in _modules():
        for mod, names in _imports(name, path):
            for n in names:
                full = f"{mod}.{n}" if mod else n
                if n.startswith("_") and not _is_module(full):
                    bad.append(f"{name} imports {n} from {mod or 'gem_jax'}")
    assert not bad, bad


def test_shared_pieces_import_no_estimator():
    bad = []
    for name, path in _modules():
        top = name.split(".")[0]
        if top in ESTIMATORS or name in ("", "sim"):
            continue
        for mod, _ in _imports(name, path):
            if mod.split(".")[0] in ESTIMATORS:
                bad.append(f"{name} imports {mod}")
    assert not bad, bad
