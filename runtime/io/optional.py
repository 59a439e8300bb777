"""Optional libraries (format readers, the viewer), imported only when a file needs them.

``require(module, what, path)`` imports ``module`` or raises ``InputError`` naming the file and
the extra that provides it, e.g. ``pip install 'diffssc[formats]'``: the base install stays
numpy + onnxruntime + scipy.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import InputError

#: module -> (PyPI package, diffssc extra)
EXTRAS = {"laspy": ("laspy", "formats"), "lazrs": ("lazrs", "formats"), "rerun": ("rerun-sdk", "viewer")}


def require(module: str, what: str, path: object) -> ModuleType:
    """``module`` imported, or an ``InputError`` with the ``pip install`` line."""
    try:
        return importlib.import_module(module)
    except ImportError:
        package, extra = EXTRAS.get(module, (module, "formats"))
        raise InputError(f"{path}: {what} need the '{extra}' extra ({package} is not installed): "
                         f"pip install 'diffssc[{extra}]'") from None


__all__ = ["EXTRAS", "require"]
