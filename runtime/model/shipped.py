"""Where the commands and benchmarks find the shipped model when ``--model`` is not given.

The search path, first match wins:

1. ``$DIFFSSC_MODEL``;
2. ``models/diffssc-synth-cpu`` under the current folder (a checkout's root, as the README's
   commands run);
3. the checkout's ``models/diffssc-synth-cpu``, beside this package's source (``runtime/`` of
   the repository: an editable install, run from any folder);
4. the copy a regular install carries: the wheel's ``diffssc_models`` package (the repository's
   ``models/`` folder, mapped in ``pyproject.toml``) holds the runtime files of the model (ONNX
   graphs, manifest, support gate, model card, the distilled student), not its training
   checkpoints or scripts.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from ..errors import InputError

#: The shipped model's folder name, under the repository's ``models/`` (package ``diffssc_models``).
NAME = "diffssc-synth-cpu"
SHIPPED = Path("models") / NAME
#: The installed package that carries the repository's ``models/`` folder.
PACKAGE = "diffssc_models"


def _checkout_root() -> Path:
    """The folder holding this package's source folder (``runtime/model/shipped.py`` -> the
    repository root in a checkout)."""
    return Path(__file__).resolve().parents[2]


def _installed_copies() -> list[Path]:
    """The model folder in each folder of the installed ``diffssc_models`` package (none when
    it is not installed; an editable install's import-hook placeholders skipped)."""
    try:
        spec = importlib.util.find_spec(PACKAGE)
    except (ImportError, ValueError):
        return []
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    return [Path(loc) / NAME for loc in locations if Path(loc).is_dir()]


def model_search_path() -> list[Path]:
    """The folders tried, in order (the module docstring), each once."""
    env = os.environ.get("DIFFSSC_MODEL")
    tried = ([Path(env)] if env else []) + [Path.cwd() / SHIPPED, _checkout_root() / SHIPPED, *_installed_copies()]
    return list(dict.fromkeys(tried))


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
