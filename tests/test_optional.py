import sys
from pathlib import Path

import pytest

from torchrl_dali import _optional
from torchrl_dali._optional import require, require_extra


def test_missing_optional_dependency_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)  # makes the import fail
    monkeypatch.setattr(_optional, "checkout_root", lambda: None)  # an installed package
    with pytest.raises(ImportError, match=r"'rliable' is needed .*pip install \"torchrl-dali\[eval\]\""):
        require("rliable")


def test_from_a_checkout_the_hint_is_an_editable_install(monkeypatch):
    root = Path(__file__).resolve().parents[1]
    assert _optional.checkout_root() == root  # the tests run from the checkout
    monkeypatch.setitem(sys.modules, "rliable", None)
    with pytest.raises(ImportError) as error:
        require("rliable")
    assert f'pip install -e "{root}[eval]"' in str(error.value)


def test_unknown_module_names_itself():
    with pytest.raises(ImportError, match="pip install no_such_module_xyz"):
        require("no_such_module_xyz")


def test_require_extra_checks_every_module_of_the_extra(monkeypatch):
    require_extra("eval")  # installed with the test extra
    monkeypatch.setitem(sys.modules, "sklearn", None)
    with pytest.raises(ImportError, match=r"'sklearn' is needed .*pip install .*\[eval\]"):
        require_extra("eval")
    with pytest.raises(ValueError, match=r"unknown extra 'evaluation'; allowed extras are \['eval', 'wandb'\]"):
        require_extra("evaluation")
