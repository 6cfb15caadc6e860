"""The API reference (docs/api/*.rst) documents every public name, each with a runnable example.

The public names are the ``__all__`` of the package and of each of its subpackages. A name counts as
documented when an autodoc directive of docs/api/ names it, or names the same object elsewhere (a
re-export). Its docstring must have an ``Examples:`` section with a ``>>>`` line. Functions, classes and
modules run their examples under ``pytest --doctest-modules``; the constants' docstrings (string literals
after the assignment, which autodoc reads from the source) are not collected there, so they run here.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import torchrl_dali

ROOT = Path(__file__).resolve().parents[1]
API = ROOT / "docs" / "api"
DIRECTIVE = re.compile(r"^\.\. (?:auto(module|class|function|exception|data)|(currentmodule))::\s*(\S+)", re.M)


def public_packages() -> list[str]:
    names = ["torchrl_dali"]
    for info in pkgutil.iter_modules(torchrl_dali.__path__):
        if info.ispkg and not info.name.startswith("_"):
            names.append(f"torchrl_dali.{info.name}")
    return names


def public_names() -> list[tuple[str, str]]:
    return [(package, name) for package in public_packages() for name in importlib.import_module(package).__all__]


def documented() -> dict[str, tuple[str, Path]]:
    """``{dotted path: (directive kind, rst file)}`` of every autodoc directive under docs/api/."""
    found = {}
    for page in sorted(API.glob("*.rst")):
        current = None
        for kind, currentmodule, target in DIRECTIVE.findall(page.read_text()):
            if currentmodule:
                current = target
                continue
            path = target if target.startswith("torchrl_dali") or current is None else f"{current}.{target}"
            found[path] = (kind, page)
    return found


def resolve(path: str):
    parts = path.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ModuleNotFoundError:
            continue
        for attribute in parts[split:]:
            obj = getattr(obj, attribute)
        return obj
    raise ImportError(path)


def attribute_docstring(path: str) -> str | None:
    """The string literal right after ``NAME = ...`` at the top level of NAME's module (autodoc's attribute doc)."""
    module_name, name = path.rsplit(".", 1)
    tree = ast.parse(inspect.getsource(importlib.import_module(module_name)))
    body = tree.body
    for statement, following in zip(body, body[1:]):
        targets = statement.targets if isinstance(statement, ast.Assign) else [getattr(statement, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            if isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
                return following.value.value if isinstance(following.value.value, str) else None
    return None


def documentation(package: str, name: str, index: dict[str, tuple[str, Path]]) -> tuple[str, str | None]:
    """``(documented path, docstring)`` of a public name; ``AssertionError`` if no directive documents it."""
    obj = getattr(importlib.import_module(package), name)
    path = f"{package}.{name}"
    if path not in index:
        same = [p for p in index if resolve(p) is obj]
        assert same, f"{path} is public (in {package}.__all__) but no directive in docs/api/*.rst documents it"
        path = same[0]
    if index[path][0] == "data":
        return path, attribute_docstring(path)
    return path, inspect.getdoc(resolve(path))


def has_example(doc: str | None) -> bool:
    return doc is not None and "Examples:" in doc and ">>>" in doc.split("Examples:", 1)[1]


def test_every_public_subpackage_has_a_page():
    modules = {path for path, (kind, _) in documented().items() if kind == "module"}
    assert set(public_packages()) <= modules, sorted(set(public_packages()) - modules)


def test_the_reference_names_only_objects_that_exist():
    for path in documented():
        resolve(path)  # raises on a stale directive (Sphinx would only warn at build time)


@pytest.mark.parametrize(("package", "name"), public_names(), ids=lambda value: value)
def test_every_public_name_is_documented_with_an_example(package, name):
    path, doc = documentation(package, name, documented())
    assert has_example(doc), f"{path}'s docstring has no 'Examples:' section with a '>>>' line"


def constant_paths() -> list[str]:
    return sorted(path for path, (kind, _) in documented().items() if kind == "data")


@pytest.mark.parametrize("path", constant_paths())
def test_constant_examples_run(path):
    doc = attribute_docstring(path)
    assert doc is not None, f"{path} has no docstring after its assignment"
    test = doctest.DocTestParser().get_doctest(doc, {}, path, path.rsplit(".", 1)[0], 0)
    assert test.examples, f"{path}'s docstring has no example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {path} failed (output above)"


def test_the_checks_catch_a_missing_example_and_a_missing_name():
    assert not has_example("Does things.\n\nArgs:\n    x: a number.")
    assert not has_example("Examples:\n    see the README")
    assert has_example("Does things.\n\nExamples:\n    >>> 1 + 1\n    2")
    with pytest.raises(AssertionError, match="no directive"):
        documentation("torchrl_dali.envs", "make_env", {})
