"""The names renamed in this release still resolve, for one release, to the new objects with a DeprecationWarning."""

from __future__ import annotations

import importlib
import sys

import pytest

import fingerik_torch
from fingerik_torch import PlanarFingers, PlanarHand
from fingerik_torch.bounded import LowerBounded
from fingerik_torch.tree import KinematicTree


@pytest.mark.parametrize(("old", "new"), [("Hand", PlanarHand), ("CoupledChain", PlanarFingers)])
def test_old_class_names_warn_and_resolve(old, new):
    for module in (fingerik_torch, fingerik_torch.finger):
        with pytest.warns(DeprecationWarning, match=f"{old} is deprecated.*{new.__name__}"):
            assert getattr(module, old) is new


def test_old_class_names_are_not_public():
    assert "Hand" not in fingerik_torch.__all__ and "CoupledChain" not in fingerik_torch.__all__
    with pytest.raises(AttributeError, match="no attribute 'Handle'"):
        fingerik_torch.finger.Handle  # noqa: B018


@pytest.mark.parametrize(
    ("old", "new", "name", "value"),
    [
        ("fingerik_torch.model", "fingerik_torch.tree", "KinematicTree", KinematicTree),
        ("fingerik_torch.geometry", "fingerik_torch.bounded", "LowerBounded", LowerBounded),
    ],
)
def test_old_modules_warn_and_resolve(old, new, name, value):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} is deprecated.*{new}"):
        module = importlib.import_module(old)
    assert getattr(module, name) is value


def test_old_submodules_are_the_new_ones():
    for name in [
        name for name in sys.modules if name == "fingerik_torch.model" or name.startswith("fingerik_torch.model.")
    ]:
        del sys.modules[name]
    with pytest.warns(DeprecationWarning):
        old = importlib.import_module("fingerik_torch.model.tree")
    assert old is importlib.import_module("fingerik_torch.tree.tree")
