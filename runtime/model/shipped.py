"""Where the commands and benchmarks find the shipped model when ``--model`` is not given.

The search path, first match wins: ``$DIFFSSC_MODEL``; ``models/diffssc-synth-cpu`` under the
current folder (a checkout's root, as the README's commands run); the same folder beside this
package's source (an editable install run from anywhere). A wheel does not carry the model.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError

SHIPPED = Path("models") / "diffssc-synth-cpu"


def model_search_path() -> list[Path]:
    """The folders tried, in order."""
    env = os.environ.get("DIFFSSC_MODEL")
    return ([Path(env)] if env else []) + [Path.cwd() / SHIPPED, Path(__file__).resolve().parents[1] / SHIPPED]


def shipped_model(model: str | None = None) -> Path:
    """``model`` if given, else the first folder of the search path holding a ``manifest.json``."""
    if model:
        return Path(model)
    tried = model_search_path()
    for folder in tried:
        if (folder / "manifest.json").is_file():
            return folder
    raise InputError(f"no model folder found (tried {', '.join(str(t) for t in tried)}); pass --model MODEL_DIR "
                     "or set DIFFSSC_MODEL")
