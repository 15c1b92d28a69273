"""Every public function, class and method has a runnable example, and the examples run.

The public surface: the names of ``ecc_jax.__all__`` (and, for the modules among them,
``ecc_jax.experiments`` and ``ecc_jax.gram``, the names of their ``__all__``), the public
functions of ``ecc_jax.synthetic``, the stack readers ``ej.open_stack`` returns, and each
public class's own methods and properties.
Constants (``METHODS``, ``MOTIONS``, ``DEMO_SIZE``) are documented by the string that
follows their assignment (an attribute docstring, which griffe/mkdocstrings render).

Each docstring must have an ``Examples:`` section with at least one ``>>>`` line; the
examples run as doctests with ``ej`` (ecc_jax), ``np``, ``jnp`` and ``jax`` in scope,
under ELLIPSIS and NORMALIZE_WHITESPACE. They print rounded values, so they pass with
and without ``jax_enable_x64`` and with ``ECC_JAX_CPU_KERNEL=0``.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import inspect
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ecc_jax as ej
import ecc_jax.synthetic
from ecc_jax.io import ImageFolder, TiffStack, VideoStack

EXTRA_MODULES = (ecc_jax.synthetic,)  # public, though not re-exported by ecc_jax
EXTRA_CLASSES = (VideoStack, TiffStack, ImageFolder)  # what ej.open_stack returns
OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


class Entry:
    """One documented object: its dotted name, docstring and where its source is."""

    def __init__(self, name: str, doc: str | None, source):
        self.name, self.doc = name, doc or ""
        try:
            self.file = inspect.getsourcefile(source)
            self.line = inspect.getsourcelines(source)[1]
        except (TypeError, OSError):
            self.file, self.line = None, 0


def _class_members(cls: type, prefix: str) -> list[Entry]:
    """The public methods and properties a class defines itself (not inherited ones)."""
    entries = []
    for name, value in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(value, property):
            entries.append(Entry(f"{prefix}.{name}", value.__doc__, value.fget))
        elif isinstance(value, staticmethod | classmethod):
            entries.append(Entry(f"{prefix}.{name}", value.__func__.__doc__, value.__func__))
        elif inspect.isfunction(value):
            entries.append(Entry(f"{prefix}.{name}", value.__doc__, value))
    return entries


def _attribute_docstring(name: str, modules) -> Entry | None:
    """The string literal right after ``name = ...`` in one of ``modules``' sources."""
    for module in modules:
        try:
            tree = ast.parse(inspect.getsource(module))
        except (TypeError, OSError):
            continue
        body = tree.body
        for node, after in zip(body, body[1:], strict=False):
            targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", 0)]
            if not any(isinstance(t, ast.Name) and t.id == name for t in targets):
                continue
            doc = None
            if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
                doc = after.value.value if isinstance(after.value.value, str) else None
            entry = Entry(f"{module.__name__}.{name}", doc, None)
            entry.file, entry.line = inspect.getsourcefile(module), node.lineno
            return entry
    return None


def _package_modules():
    return [m for n, m in sorted(sys.modules.items()) if n.startswith("ecc_jax") and m]


def _entries(module: types.ModuleType, prefix: str) -> list[Entry]:
    entries = []
    for name in module.__all__:
        if name == "__version__":
            continue
        obj = getattr(module, name)
        dotted = f"{prefix}.{name}"
        if isinstance(obj, types.ModuleType):
            entries += _entries(obj, obj.__name__)
        elif inspect.isclass(obj):
            entries.append(Entry(dotted, obj.__doc__, obj))
            entries += _class_members(obj, dotted)
        elif callable(obj):
            entries.append(Entry(dotted, obj.__doc__, obj))
        else:  # a constant: its attribute docstring, where it is defined
            defined_in = [module] + [m for m in _package_modules() if m is not module]
            entry = _attribute_docstring(name, defined_in)
            entries.append(entry if entry is not None else Entry(dotted, None, None))
    return entries


def public_surface() -> list[Entry]:
    entries = _entries(ej, "ecc_jax")
    for module in EXTRA_MODULES:
        entries += _entries(importlib.import_module(module.__name__), module.__name__)
    for cls in EXTRA_CLASSES:
        dotted = f"{cls.__module__}.{cls.__name__}"
        entries += [Entry(dotted, cls.__doc__, cls), *_class_members(cls, dotted)]
    unique = {}
    for entry in entries:
        unique.setdefault(entry.name, entry)
    return list(unique.values())


SURFACE = public_surface()


def _has_example(doc: str) -> bool:
    _, found, section = doc.partition("Examples:")
    return bool(found) and ">>>" in section


def test_every_public_object_has_an_example():
    missing = [e.name for e in SURFACE if not _has_example(e.doc)]
    assert not missing, f"no 'Examples:' section with a '>>>' line: {', '.join(missing)}"


def test_the_surface_is_what_the_docs_promise():
    names = {e.name for e in SURFACE}
    for expected in (
        "ecc_jax.align",
        "ecc_jax.Status.describe",
        "ecc_jax.Alignment.ok",
        "ecc_jax.StackAlignment.from_csv",
        "ecc_jax.AbstractMethod.step",
        "ecc_jax.Motion.matrix",
        "ecc_jax.methods.METHODS",
        "ecc_jax.warps.MOTIONS",
        "ecc_jax.experiments.make_pairs",
        "ecc_jax.gram.forward_gram",
        "ecc_jax.synthetic.demo_pair",
    ):
        assert expected in names


# Examples that compile programs of their own for 10 s or more on 2 cores (the alignments'
# own examples, ecc_jax.align and ecc_jax.align_batch, stay in the default run).
SLOW_EXAMPLES = {
    "ecc_jax.AbstractMethod",
    "ecc_jax.AbstractMethod.step",
    "ecc_jax.Alignment",
    "ecc_jax.FreeformStackAlignment",
    "ecc_jax.PatchAlignment",
    "ecc_jax.PatchStackAlignment",
    "ecc_jax.StackAlignment",
    "ecc_jax.align_freeform",
    "ecc_jax.align_freeform_batch",
    "ecc_jax.experiments.Pairs",
    "ecc_jax.experiments.errors",
}


def _example(entry: Entry):
    slow = entry.name in SLOW_EXAMPLES
    return pytest.param(entry, id=entry.name, marks=[pytest.mark.slow] if slow else [])


@pytest.mark.parametrize("entry", [_example(e) for e in SURFACE if _has_example(e.doc)])
def test_example_runs(entry):
    globs = {"ej": ej, "np": np, "jnp": jnp, "jax": jax}
    test = doctest.DocTestParser().get_doctest(entry.doc, globs, entry.name, entry.file, entry.line)
    report = []
    runner = doctest.DocTestRunner(optionflags=OPTIONS)
    result = runner.run(test, out=report.append)
    assert result.attempted > 0
    if result.failed:
        pytest.fail("".join(report), pytrace=False)
