import sys

import pytest

from torchrl_dali._optional import require, require_extra


def test_missing_optional_dependency_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)  # makes the import fail
    with pytest.raises(ImportError, match=r"'rliable' is needed .*pip install \"torchrl-dali\[eval\]\""):
        require("rliable")


def test_unknown_module_names_itself():
    with pytest.raises(ImportError, match="pip install no_such_module_xyz"):
        require("no_such_module_xyz")


def test_require_extra_checks_every_module_of_the_extra(monkeypatch):
    require_extra("eval")  # installed with the test extra
    monkeypatch.setitem(sys.modules, "sklearn", None)
    with pytest.raises(ImportError, match=r"'sklearn' is needed .*torchrl-dali\[eval\]"):
        require_extra("eval")
    with pytest.raises(ValueError, match=r"unknown extra 'evaluation'; allowed extras are \['eval', 'wandb'\]"):
        require_extra("evaluation")
