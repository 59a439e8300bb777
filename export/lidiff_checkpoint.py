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
refused with that global named: nothing it carries is executed. Before it is unpickled, every
record of the zip archive must pass its CRC check: a damaged or truncated file is called so.

The key table (:func:`checked_state`) checks a net's keys, shapes, dtypes and values against
the net built on the meta device, so no weight of a net exists before its checkpoint passed.
"""

from __future__ import annotations

import pickle
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from diffssc.models.lidiff import ME_TO_OURS
from diffssc_runtime.errors import InputError
from diffssc_runtime.lidiff.manifest import LAYOUTS as LAYOUT_NAMES

__all__ = ["LAYOUTS", "REFINE_PREFIX", "LidiffCheckpoint", "checked_state", "read_checkpoint", "detect_layout",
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
#: How to turn a checkpoint the reader refuses into one it reads.
RESAVE_PLAIN = ("In your own trusted environment, load it and re-save it with plain types: "
                "torch.save({'state_dict': dict(ckpt['state_dict']), 'hyper_parameters': <its values as dicts of "
                "numbers, strings and lists>}, 'plain.ckpt').")
DAMAGED = "{path}: damaged or truncated ({why}): re-download or re-copy it"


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


def _refused_global(message: str) -> str | None:
    """The global torch's weights-only reader refused (``Unsupported global: GLOBAL getattr``,
    ``unsupported GLOBAL posix.system``), None when its message names none."""
    found = re.search(r"GLOBAL ([\w.]+)", message)
    return found.group(1) if found else None


def _unpickler_reason(message: str) -> str:
    """torch's reason for a refusal without its advice (which would suggest running the pickle)."""
    tail = message.split("WeightsUnpickler error:", 1)[1] if "WeightsUnpickler error:" in message else ""
    reason = " ".join(tail.split("Check the documentation")[0].split(". Please use")[0].split())
    return reason[:200] or "an object other than tensors and plain data"


def _refused_pickle(path: Path, message: str) -> InputError:
    """The refusal of a checkpoint whose pickle the weights-only reader does not take."""
    name = _refused_global(message)
    what = (f"the checkpoint pickles the global {name} (code or a class, not tensors and plain data), so it is not a "
            "plain Lightning checkpoint: it was saved with custom classes" if name else
            f"the checkpoint's pickle holds what a plain Lightning checkpoint never does ({_unpickler_reason(message)})")
    return InputError(f"{path}: refused: {what}. diffssc never runs pickled code. {RESAVE_PLAIN}")


def _check_archive(path: Path) -> None:
    """Refuse a file that is not the zip archive ``torch.save`` writes, or one whose records fail
    their CRC check (a flipped byte, a cut copy), before anything is unpickled."""
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            if f.read(4) == b"PK\x03\x04":  # a zip's first record, but no directory at the end
                raise InputError(DAMAGED.format(path=path, why="a zip archive without the directory at its end"))
        raise InputError(f"{path}: not a readable torch checkpoint (not the zip format torch.save writes since "
                         "torch 1.6; a truncated download or another file type)")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, zlib.error) as exc:
        raise InputError(DAMAGED.format(path=path, why=f"its records cannot be read: {exc}")) from None
    if bad is not None:
        raise InputError(DAMAGED.format(path=path, why=f"its record {bad} fails its CRC check"))


def _check_state_keys(path: Path, state: dict) -> None:
    """Every ``state_dict`` key a string, every value a tensor."""
    odd = [k for k in state if not isinstance(k, str)]
    if odd:
        raise InputError(f"{path}: state_dict keys that are not strings: {', '.join(map(repr, odd[:_SHOWN]))}; a state "
                         f"dict maps parameter names to tensors. {RESAVE_PLAIN}")
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InputError(f"{path}: state_dict entries that are not tensors: {', '.join(bad[:_SHOWN])}")


def read_checkpoint(path: str | Path) -> LidiffCheckpoint:
    """The state dict and hyper-parameters of a Lightning checkpoint, read with
    ``weights_only=True`` (see the module docstring). Errors name the file and the fix."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint file")
    _check_archive(path)
    aliases = [(dict, name) for name in _ATTRIBUTE_DICTS]  # a dict with attribute access: read as a dict
    try:
        with torch.serialization.safe_globals(aliases):
            raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _refused_pickle(path, str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - whatever torch raises on records it cannot decode
        raise InputError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {str(exc)[:200]}); its "
                         "records are intact (they pass their CRC check), so it was written wrongly: re-save it "
                         "with torch.save") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("state_dict"), dict):
        raise InputError(f"{path}: no 'state_dict' in the checkpoint; expected a Lightning checkpoint (.ckpt)")
    _check_state_keys(path, raw["state_dict"])
    hparams = _plain(raw.get("hyper_parameters"))
    if hparams is None:
        hparams = {}
    if not isinstance(hparams, dict):
        raise InputError(f"{path}: hyper_parameters is a {type(raw['hyper_parameters']).__name__}, not a dict of "
                         f"sections (diff, train, model, data). {RESAVE_PLAIN}")
    return LidiffCheckpoint(path, dict(raw["state_dict"]), hparams)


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


def _meta_state(build: Callable[[], nn.Module]) -> dict[str, torch.Tensor]:
    """The state dict of the net ``build()`` makes, on the meta device: names, shapes and dtypes,
    no memory (a net of any width costs nothing to describe)."""
    with torch.device("meta"):
        return build().state_dict()


def _kind(t: torch.Tensor) -> str:
    return "a float tensor" if t.is_floating_point() else "an integer tensor"


def _typed(value: torch.Tensor, expected: torch.Tensor) -> bool:
    """A dense CPU tensor of the expected kind: real floating point for weights and statistics,
    integer for counters (``num_batches_tracked``); never complex or bool."""
    if value.layout != torch.strided or value.device.type != "cpu":
        return False
    if expected.is_floating_point():
        return value.is_floating_point()
    return not (value.is_floating_point() or value.is_complex() or value.dtype == torch.bool)


def _value_faults(given: dict[str, torch.Tensor], expected: dict[str, torch.Tensor],
                  prefix: str) -> list[tuple[str, list[str], str]]:
    """(kind, named keys, fix) of each fault of the values: dtypes, NaN / Inf, negative variances."""
    typed = [f"{prefix}{k} {str(given[k].dtype).replace('torch.', '')} (expected {_kind(v)})"
             for k, v in expected.items() if not _typed(given[k], v)]
    if typed:
        return [("wrongly typed", typed, "The published nets hold float32 weights and int64 counters: re-save the "
                                         "checkpoint from its trained weights.")]
    floats = [k for k, v in expected.items() if v.is_floating_point()]
    bad = {k: int((~torch.isfinite(given[k].to(expected[k].dtype))).sum()) for k in floats}
    nonfinite = [f"{prefix}{k} ({n} NaN/Inf of {given[k].numel()} values)" for k, n in bad.items() if n]
    negative = [f"{prefix}{k} ({int((given[k] < 0).sum())} of {given[k].numel()} values < 0)" for k in floats
                if k.endswith(".running_var") and bool((given[k] < 0).any())]
    return [f for f in (
        ("non-finite", nonfinite, "The weights are damaged (a diverged run or a broken conversion): re-save the "
                                  "checkpoint from finite weights."),
        ("negative running_var", negative, "A variance is never negative: the BatchNorm statistics are damaged; "
                                           "re-save the checkpoint from its trained statistics."),
    ) if f[1]]


def checked_state(build: Callable[[], nn.Module], ckpt: LidiffCheckpoint, prefix: str, what: str,
                  fix: str) -> dict[str, torch.Tensor]:
    """The keys under ``prefix`` as the state dict of the net ``build()`` makes, checked before any
    of its weights exist (the net is described on the meta device): every key of the net present,
    no other, every shape equal (``fix`` says what sets the widths), every dtype of the net's kind,
    every float finite, every BatchNorm ``running_var`` >= 0; each refusal names all its keys.
    Returns the tensors in our layout (:func:`_convert`), for ``load_state_dict``."""
    given = {k[len(prefix):]: v for k, v in ckpt.state.items() if k.startswith(prefix)}
    expected = _meta_state(build)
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
        _refuse(ckpt.path, what, "mis-shaped", shapes, fix)
    for kind, keys, value_fix in _value_faults(given, expected, prefix):
        _refuse(ckpt.path, what, kind, keys, value_fix)
    return {k: _convert(k, given[k], v) for k, v in expected.items()}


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
    :func:`checked_state` (kernel rows back in MinkowskiEngine's offset order)."""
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
