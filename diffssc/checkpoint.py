"""Checkpoints: safetensors weights (config in the metadata) + config JSON + training state,
all on the CPU whatever device trained them (they load and resume anywhere).

Layout of a run folder ``OUT``::

    OUT/config.json                         the config of the run (written at start)
    OUT/metrics.jsonl                       one JSON object per logged step / validation
    OUT/checkpoints/step_00000020/model.safetensors   weights; metadata: net, step, config JSON
    OUT/checkpoints/step_00000020/config.json
    OUT/checkpoints/step_00000020/train_state.pt      optimizer + torch/numpy/python RNG state
    OUT/checkpoints/latest.json             {"step": 20, "dir": "step_00000020"} (written last)

Every file is written atomically (temp file + ``os.replace``) and ``latest.json`` only after the
step's three files exist, so a kill at any moment leaves the previous checkpoint usable.
"""

from __future__ import annotations

import io
import json
import random
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from diffssc_runtime.errors import InputError
from diffssc_runtime.io.files import atomic_write_bytes

from .config import Config

__all__ = ["save_checkpoint", "latest_checkpoint", "read_safetensors", "CHECKPOINT_FILES", "checkpoint_folder", "find_checkpoint", "load_checkpoint", "Checkpoint", "rng_state",
           "set_rng_state"]


def rng_state() -> dict[str, Any]:
    """torch, numpy and python global RNG states."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _to_cpu(obj: Any) -> Any:
    """Every tensor of a (nested) state dict on the CPU, so checkpoints load on any device."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def save_checkpoint(
    run_dir: str | Path,
    net: str,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    config: Config,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the checkpoint of ``step`` and point ``latest.json`` at it; returns its folder."""
    ckpt_root = Path(run_dir) / "checkpoints"
    name = f"step_{step:08d}"
    folder = ckpt_root / name
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    meta = {"net": net, "step": str(step), "config": json.dumps(config.to_dict())}
    atomic_write_bytes(folder / "model.safetensors", st_save(tensors, metadata=meta))
    atomic_write_bytes(folder / "config.json", config.to_json().encode())
    buf = io.BytesIO()
    torch.save({"step": step, "net": net, "optimizer": _to_cpu(optimizer.state_dict()), "rng": rng_state(), "extra": extra or {}}, buf)
    atomic_write_bytes(folder / "train_state.pt", buf.getvalue())
    atomic_write_bytes(ckpt_root / "latest.json", (json.dumps({"step": step, "dir": name}) + "\n").encode())
    return folder


#: The files of a complete checkpoint folder (``latest.json`` names one only once all exist).
CHECKPOINT_FILES = ("model.safetensors", "config.json", "train_state.pt")


def _newest_complete(root: Path) -> Path | None:
    folders = sorted(d for d in root.glob("step_*") if d.is_dir() and all((d / f).is_file() for f in CHECKPOINT_FILES))
    return folders[-1] if folders else None


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """Folder of the newest complete checkpoint of a run, or None. A ``latest.json`` that is
    unreadable (empty, torn, edited) or names a missing folder falls back, with a warning, to
    the newest ``step_*`` folder holding all of ``CHECKPOINT_FILES``."""
    root = Path(run_dir) / "checkpoints"
    pointer = root / "latest.json"
    if not pointer.is_file():
        return None
    try:
        folder = root / str(json.loads(pointer.read_text())["dir"])
        if all((folder / f).is_file() for f in CHECKPOINT_FILES):
            return folder
        why = f"names {folder.name}, which is incomplete"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        why = f"is unreadable ({type(exc).__name__})"
    found = _newest_complete(root)
    warnings.warn(f"{pointer} {why}; using the newest complete checkpoint, "
                  f"{found.name if found else 'none'}", stacklevel=2)
    return found


def checkpoint_folder(checkpoints: str | Path, net: str) -> Path:
    """The checkpoint of ``net`` under ``checkpoints``: the latest one of the run folder
    ``CHECKPOINTS/net``, or that folder itself when it holds ``model.safetensors`` (a model
    folder's ``checkpoints/``)."""
    from diffssc_runtime.errors import ModelError

    run = Path(checkpoints) / net
    folder = latest_checkpoint(run) or run
    if not (folder / "model.safetensors").is_file():
        raise ModelError(f"no {net} checkpoint under {run} (expected a run folder of `diffssc train {net} --out {run}`)")
    return folder


def find_checkpoint(source: str | Path, net: str) -> Path:
    """The checkpoint folder ``source`` names for ``net``: ``source`` itself (it holds
    ``model.safetensors``), the latest checkpoint of a run folder, or that of ``source/net`` (a
    folder of run folders, a model folder's ``checkpoints``)."""
    src = Path(source)
    if (src / "model.safetensors").is_file():
        return src
    return latest_checkpoint(src) or checkpoint_folder(src, net)


@dataclass
class Checkpoint:
    """A loaded checkpoint: ``weights`` (name -> tensor), ``config``, ``net``, ``step`` and the
    training ``state`` (None when ``with_state=False``)."""

    weights: dict[str, torch.Tensor]
    config: Config
    net: str
    step: int
    state: dict[str, Any] | None


def load_checkpoint(folder: str | Path, with_state: bool = True) -> Checkpoint:
    """Load ``model.safetensors`` (+ ``train_state.pt``) of a checkpoint folder."""
    folder = Path(folder)
    wpath = folder / "model.safetensors"
    if not wpath.is_file():
        raise InputError(f"checkpoint weights missing: {wpath}")
    weights, meta = read_safetensors(wpath)
    config = Config.from_dict(json.loads(meta["config"])) if "config" in meta else Config.from_json((folder / "config.json").read_text())
    state = None
    if with_state:
        spath = folder / "train_state.pt"
        try:
            state = torch.load(spath, weights_only=False, map_location="cpu")
        except (OSError, RuntimeError, EOFError, ValueError) as exc:
            raise InputError(f"{spath}: not a readable training state, truncated or damaged ({type(exc).__name__}); "
                             "resume from an earlier checkpoint (point latest.json at it) or start again") from None
    return Checkpoint(weights, config, meta.get("net", ""), int(meta.get("step", -1)), state)


def read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and metadata of a ``.safetensors`` file; a truncated or damaged file is an
    ``InputError`` naming it (safetensors' own error does not)."""
    raw = path.read_bytes()
    try:
        weights = st_load(raw)
        header_len = int.from_bytes(raw[:8], "little")
        meta = json.loads(raw[8:8 + header_len]).get("__metadata__") or {}
    except Exception as exc:  # noqa: BLE001 - SafetensorError is not importable by a stable name
        raise InputError(f"{path}: not a readable safetensors file, truncated or damaged ({type(exc).__name__}: "
                         f"{str(exc)[:120]}); copy or export it again") from None
    return weights, meta
