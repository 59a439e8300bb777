"""Reading LiDiff-family Lightning checkpoints without running pickled code, and loading their
state dicts into ``diffssc.models.lidiff`` by a key table that refuses what it does not know.

Layouts (the prefixes of ``checkpoint["state_dict"]``):

- ``lidiff``: LiDiff's ``diff_net.ckpt`` — ``partial_enc.*`` (``MinkGlobalEnc``) and ``model.*``
  (``MinkUNetDiff``); any other key is refused.
- ``scorelidar``: ScoreLiDAR's distilled ``diff_net.ckpt`` — ``partial_enc.*`` and the student
  ``generator.*``; the other nets of its distillation (the teacher and score nets) are
  skipped and counted.
- refinement: LiDiff's ``refine_net.ckpt`` — ``model_refine.*`` (``MinkUNet``, 6 offsets per point).

``torch.load(weights_only=True)`` unpickles tensors, containers and numbers only; Lightning's
``AttributeDict`` (the class of ``hyper_parameters``) is read as a plain dict under its four
module names. A checkpoint that pickles anything else (a class, a function, ``os.system``) is
refused with that global named: nothing it carries is executed.
"""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from diffssc.models.lidiff import ME_TO_OURS
from diffssc_runtime.errors import InputError
from diffssc_runtime.lidiff.manifest import LAYOUTS as LAYOUT_NAMES

__all__ = ["LAYOUTS", "REFINE_PREFIX", "LidiffCheckpoint", "load_state", "read_checkpoint", "detect_layout",
           "minkowski_state", "write_checkpoint"]

#: layout -> (encoder prefix, denoiser prefix, refuse keys of other prefixes)
LAYOUTS: dict[str, tuple[str, str, bool]] = {
    "lidiff": ("partial_enc.", "model.", True),
    "scorelidar": ("partial_enc.", "generator.", False),
}
assert tuple(LAYOUTS) == LAYOUT_NAMES
REFINE_PREFIX = "model_refine."
#: Where Lightning versions define ``AttributeDict``.
_ATTRIBUTE_DICTS = (
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
    "lightning.pytorch.utilities.parsing.AttributeDict",
)
_SHOWN = 6  # keys named in a refusal


@dataclass(frozen=True)
class LidiffCheckpoint:
    """A checkpoint's ``state_dict`` and ``hyper_parameters`` (plain dicts) and its file."""

    path: Path
    state: dict[str, torch.Tensor]
    hparams: dict[str, Any]


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _unpickler_reason(message: str) -> str:
    """The reason of torch's weights-only refusal (``Unsupported global: GLOBAL getattr ...``)."""
    for line in message.splitlines():
        if "WeightsUnpickler error:" in line:
            tail = line.split("WeightsUnpickler error:", 1)[1].strip() or message
            return tail.split(". Please use")[0][:300]
    return message.splitlines()[0][:300] if message else "unknown reason"


def read_checkpoint(path: str | Path) -> LidiffCheckpoint:
    """The state dict and hyper-parameters of a Lightning checkpoint, read with
    ``weights_only=True`` (see the module docstring). Errors name the file and the fix."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise InputError(f"{path}: not a readable torch checkpoint (not the zip format torch.save writes since "
                         "torch 1.6; a truncated download or another file type)")
    aliases = [(dict, name) for name in _ATTRIBUTE_DICTS]  # a dict with attribute access: read as a dict
    try:
        with torch.serialization.safe_globals(aliases):
            raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        why = _unpickler_reason(str(exc))
        raise InputError(
            f"{path}: refused, the checkpoint pickles objects other than tensors and plain data "
            f"({why[:300]}). diffssc never runs pickled code; re-save it as "
            "torch.save({'state_dict': ckpt['state_dict'], 'hyper_parameters': dict(ckpt['hyper_parameters'])})"
        ) from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise InputError(f"{path}: not a readable torch checkpoint ({exc})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("state_dict"), dict):
        raise InputError(f"{path}: no 'state_dict' in the checkpoint; expected a Lightning checkpoint (.ckpt)")
    state = raw["state_dict"]
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InputError(f"{path}: state_dict entries that are not tensors: {', '.join(map(str, bad[:_SHOWN]))}")
    return LidiffCheckpoint(path, dict(state), _plain(raw.get("hyper_parameters") or {}))


def detect_layout(ckpt: LidiffCheckpoint) -> str:
    """``scorelidar`` if the state dict has ``generator.*`` keys, else ``lidiff``."""
    return "scorelidar" if any(k.startswith("generator.") for k in ckpt.state) else "lidiff"


def _convert(key: str, value: torch.Tensor, expected: torch.Tensor) -> torch.Tensor:
    """A checkpoint tensor in our layout: 3x3x3 / 2x2x2 kernels get their offset rows permuted
    from MinkowskiEngine's order to ours; everything else is copied."""
    if key.endswith(".kernel") and value.ndim == 3 and value.shape[0] in ME_TO_OURS:
        out = torch.empty_like(value)
        out[torch.from_numpy(ME_TO_OURS[value.shape[0]])] = value
        return out.to(expected.dtype)
    return value.to(expected.dtype)


def _refuse(path: Path, what: str, kind: str, keys: list[str], fix: str) -> None:
    shown = ", ".join(keys[:_SHOWN]) + (f" (+{len(keys) - _SHOWN} more)" if len(keys) > _SHOWN else "")
    raise InputError(f"{path}: {len(keys)} {kind} key(s) for the {what}: {shown}. {fix}")


def load_state(module: nn.Module, ckpt: LidiffCheckpoint, prefix: str, what: str) -> int:
    """Load the keys under ``prefix`` into ``module`` (strict: every key of the module present,
    no extra key, every shape equal, all named in the refusal). Returns the keys loaded."""
    given = {k[len(prefix):]: v for k, v in ckpt.state.items() if k.startswith(prefix)}
    expected = module.state_dict()
    if not given:
        raise InputError(f"{ckpt.path}: no '{prefix}*' keys: not a checkpoint with a {what}")
    missing = sorted(set(expected) - set(given))
    if missing:
        _refuse(ckpt.path, what, "missing", [prefix + k for k in missing],
                "The checkpoint is not of the published architecture (or is truncated).")
    extra = sorted(set(given) - set(expected))
    if extra:
        _refuse(ckpt.path, what, "unknown", [prefix + k for k in extra],
                "The architecture differs from the published one; diffssc imports only that.")
    shapes = [f"{prefix}{k} {tuple(given[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
              if tuple(given[k].shape) != tuple(v.shape)]
    if shapes:
        _refuse(ckpt.path, what, "mis-shaped", shapes, "Check model.out_dim in the hyper-parameters.")
    module.load_state_dict({k: _convert(k, given[k], v) for k, v in expected.items()})
    return len(expected)


def check_prefixes(ckpt: LidiffCheckpoint, prefixes: tuple[str, ...], refuse_others: bool) -> dict[str, int]:
    """Keys outside ``prefixes``: refused (named) when ``refuse_others``, else counted per first
    name component (returned)."""
    others = sorted(k for k in ckpt.state if not k.startswith(prefixes))
    if others and refuse_others:
        _refuse(ckpt.path, "net", "unknown", others, f"Expected only {', '.join(p + '*' for p in prefixes)} keys.")
    counts: dict[str, int] = {}
    for k in others:
        counts[k.split(".")[0]] = counts.get(k.split(".")[0], 0) + 1
    return counts


def minkowski_state(module: nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    """``module``'s state dict under ``prefix`` in the published layout: the inverse of
    :func:`load_state` (kernel rows back in MinkowskiEngine's offset order)."""
    out = {}
    for key, value in module.state_dict().items():
        if key.endswith(".kernel") and value.ndim == 3 and value.shape[0] in ME_TO_OURS:
            value = value[torch.from_numpy(ME_TO_OURS[value.shape[0]])]
        out[prefix + key] = value.detach().clone()
    return out


def write_checkpoint(path: str | Path, parts: dict[str, nn.Module], hparams: dict[str, Any]) -> Path:
    """A Lightning-style checkpoint of ``parts`` (``{prefix: module}``) with ``hparams``, as
    LiDiff's training writes it (e.g. random weights for the benchmarks, or a round trip)."""
    state: dict[str, torch.Tensor] = {}
    for prefix, module in parts.items():
        state.update(minkowski_state(module, prefix))
    path = Path(path)
    torch.save({"state_dict": state, "hyper_parameters": hparams}, path)
    return path
