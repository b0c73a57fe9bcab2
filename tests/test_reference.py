"""The API reference: every public function and class of ``gem_jax``, ``gem_jax.sim`` and
``gem_jax.colmap`` (where pycolmap is installed) has a summary, documents each of its arguments (and a result type each of its fields)
and its return value, and cross-references by autorefs rather than Sphinx roles."""

import dataclasses
import inspect
import re

import pytest

import gem_jax
from gem_jax import sim

ROLE = re.compile(r":(func|class|mod|data|meth|attr|obj):`")


def _modules():
    try:
        import gem_jax.colmap as colmap
    except ImportError:
        return (gem_jax, sim)
    return (gem_jax, sim, colmap)


def _public():
    for module in _modules():
        for name in dir(module):
            obj = getattr(module, name)
            if name.startswith("_") or inspect.ismodule(obj):
                continue
            if inspect.isfunction(obj) or inspect.isclass(obj) or callable(obj):
                yield f"{module.__name__}.{name}", obj


PUBLIC = dict(_public())


def _section(doc, title):
    """The text of a ``**Title:**`` section, up to the next such heading."""
    m = re.search(rf"\*\*{title}:\*\*(.*?)(?=\n\s*\*\*[A-Z][a-z]+:\*\*|\Z)", doc, re.S)
    return None if m is None else m.group(1)


def _parameters(obj):
    fn = obj.__init__ if inspect.isclass(obj) else obj
    try:
        sig = inspect.signature(inspect.unwrap(fn))
    except (TypeError, ValueError):
        return []
    return [p for p in sig.parameters if p not in ("self", "args", "kwargs")]


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_public_object_is_documented(name):
    obj = PUBLIC[name]
    doc = inspect.getdoc(obj) or ""
    assert doc.strip(), f"{name} has no docstring"
    assert not ROLE.search(doc), f"{name}: a Sphinx role renders raw; use [`name`][]"
    if inspect.isclass(obj) and dataclasses.is_dataclass(obj):  # eqx.Module: its fields
        fields = [f.name for f in dataclasses.fields(obj) if not f.name.startswith("_")]
        missing = [f for f in fields if f"`{f}`" not in doc]
        assert not missing, f"{name} does not document its fields {missing}"
        return
    if inspect.isclass(obj):  # RESULTS: an enumeration, its codes in its docstring
        return
    args = _section(doc, "Arguments")
    params = _parameters(obj)
    if params:
        assert args is not None, f"{name} has no **Arguments:** section"
        missing = [p for p in params if f"`{p}`" not in args]
        assert not missing, f"{name} does not document {missing}"
    assert _section(doc, "Returns") is not None, f"{name} has no **Returns:** section"
