import sys

import pytest

from torchrl_dali._optional import require


def test_missing_optional_dependency_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)  # makes the import fail
    with pytest.raises(ImportError, match=r"'rliable' is needed .*pip install \"torchrl-dali\[eval\]\""):
        require("rliable")


def test_unknown_module_names_itself():
    with pytest.raises(ImportError, match="pip install no_such_module_xyz"):
        require("no_such_module_xyz")
