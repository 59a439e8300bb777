"""One serialisation for every typed config (docs/design.md, habits 3 and 10): ``to_dict`` / ``from_dict``
over the dataclass fields, nested sections included, unknown keys rejected by name, scalar
values checked against the field types (an int is accepted for a float)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

import numpy as np

from .errors import InputError


def is_integer(value: Any) -> bool:
    """An integer setting's check: a Python or numpy int, not a bool (``True`` is an int)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """A real number setting's check: an int or float (numpy's too), not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def to_plain(value: Any) -> Any:
    """JSON-ready value: nested sections -> dicts, sequences -> lists, numpy scalars -> Python."""
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def merge_config(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied: objects merge key by key (recursively), any other
    value (lists included) replaces the base's. Neither argument is changed."""
    out = dict(base)
    for key, value in overrides.items():
        below = out.get(key)
        out[key] = merge_config(below, value) if isinstance(value, dict) and isinstance(below, dict) else value
    return out


def differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """``["section.key: old -> new", ...]`` for every leaf where two nested dicts differ (sorted)."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


_SCALARS = (bool, int, float, str)


def _check_scalar(tp: type, value: Any) -> None:
    """InputError unless ``value`` is a ``tp`` (bool is no number; an int is a float)."""
    accepted = (int, float) if tp is float else tp
    if isinstance(value, bool) != (tp is bool) or not isinstance(value, accepted):
        raise InputError(f"expected {tp.__name__}, got {value!r}")


def from_plain(tp: Any, value: Any) -> Any:
    """Inverse of ``to_plain`` for a field of type ``tp`` (scalars type-checked)."""
    if tp in _SCALARS:
        _check_scalar(tp, value)
    if isinstance(tp, type) and hasattr(tp, "from_dict"):
        if not isinstance(value, dict):
            raise InputError(f"{tp.__name__} section must be a JSON object, got {value!r}")
        return tp.from_dict(value)
    origin = typing.get_origin(tp)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"expected a list, got {value!r}")
        args = typing.get_args(tp)
        items = [from_plain(args[0], v) for v in value] if args else list(value)
        return tuple(items) if origin is tuple else items
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


class ConfigSection:
    """Mixin for config dataclasses: ``to_dict`` / ``from_dict`` (unknown keys -> InputError)."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, data: dict[str, Any]):  # noqa: ANN206
        known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown {cls.__name__} keys {unknown}; known keys: {sorted(known)}")
        hints = typing.get_type_hints(cls)
        values = {}
        for k, v in data.items():
            try:
                values[k] = from_plain(hints[k], v)
            except InputError as exc:
                raise InputError(f"{cls.__name__}.{k}: {exc}") from exc
        return cls(**values)
