"""Deprecated alias of ``fingerik_torch.tree`` (the kinematic-tree code, renamed so that it is not mistaken for
the bundled ``models/``): ``fingerik_torch.model`` and its modules resolve to ``fingerik_torch.tree``'s."""

import sys
from importlib import import_module
from typing import Any

from .._deprecation import warn_renamed

warn_renamed("fingerik_torch.model", "fingerik_torch.tree")
for _module in ("coupling", "description", "fingers", "kernel", "layout", "protocol", "tree"):
    sys.modules[f"{__name__}.{_module}"] = import_module(f"fingerik_torch.tree.{_module}")


def __getattr__(name: str) -> Any:
    return getattr(import_module("fingerik_torch.tree"), name)
