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
EXTRAS = {"laspy": ("laspy", "formats"), "lazrs": ("lazrs", "formats"), "rosbags": ("rosbags", "formats"),
          "rerun": ("rerun-sdk", "viewer")}


#: modules that come with a system install, not from PyPI -> how to get them
ROS2 = ("a ROS 2 install, not PyPI: source /opt/ros/<distro>/setup.bash (e.g. humble, jazzy) in this shell and run "
        "diffssc with that ROS's Python (Humble: 3.10, Jazzy: 3.12)")
SYSTEM = {"rclpy": ROS2, "sensor_msgs": ROS2, "std_msgs": ROS2}


def require(module: str, what: str, path: object) -> ModuleType:
    """``module`` imported, or an ``InputError`` with the ``pip install`` line (or, for a
    ``SYSTEM`` module, where it comes from)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        if top in SYSTEM:
            raise InputError(f"{path}: {what} need {top} ({exc}), which comes with {SYSTEM[top]}") from None
        package, extra = EXTRAS.get(module, (module, "formats"))
        raise InputError(f"{path}: {what} need the '{extra}' extra ({package} is not installed): "
                         f"pip install 'diffssc[{extra}]'") from None


__all__ = ["EXTRAS", "SYSTEM", "require"]
