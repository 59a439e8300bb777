"""The timesteps a sampler visits: diffusers' ``leading``, ``trailing`` and ``linspace`` spacings."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..config_base import is_integer
from ..errors import InputError

TIMESTEP_SPACINGS: tuple[str, ...] = ("leading", "trailing", "linspace")


def check_steps(steps: Any, num_train_timesteps: int | None) -> int:
    if not is_integer(steps):
        raise InputError(f"sampler steps must be an integer, got {steps!r}")
    upper = "T" if num_train_timesteps is None else str(num_train_timesteps)
    if steps < 1 or (num_train_timesteps is not None and steps > num_train_timesteps):
        raise InputError(
            f"sampler steps must satisfy 1 <= steps <= {upper} (the schedule's "
            f"num_train_timesteps), got {steps}; pass e.g. --steps 50"
        )
    return int(steps)


def make_timesteps(
    num_train_timesteps: int, steps: int, spacing: str = "trailing", steps_offset: int = 0
) -> np.ndarray:
    """Descending int64 timesteps with diffusers' spacing semantics.

    - ``leading``: ``arange(0, S) * (T // S) + steps_offset``
    - ``trailing``: ``round(arange(T, 0, -T / S)) - 1``
    - ``linspace``: ``round(linspace(0, T - 1, S))``

    Raises :class:`InputError` for S outside [1, T], an unknown spacing, or timesteps that fall
    outside [0, T-1] / repeat (only possible through ``steps_offset``).
    """
    T = int(num_train_timesteps)
    S = check_steps(steps, T)
    if spacing == "leading":
        ts = np.arange(0, S, dtype=np.int64) * (T // S) + int(steps_offset)
    elif spacing == "trailing":
        ts = np.round(np.arange(T, 0, -T / S)).astype(np.int64) - 1
    elif spacing == "linspace":
        ts = np.round(np.linspace(0, T - 1, S)).astype(np.int64)
    else:
        raise InputError(
            f"unknown timestep_spacing {spacing!r}; choose one of {', '.join(TIMESTEP_SPACINGS)}"
        )
    ts = np.sort(ts)[::-1].astype(np.int64)
    if ts.size != S or ts.min() < 0 or ts.max() > T - 1 or np.unique(ts).size != S:
        raise InputError(
            f"timesteps {ts.tolist()[:8]}... for steps={S}, spacing={spacing!r}, "
            f"steps_offset={steps_offset} are not {S} distinct values in [0, {T - 1}]; "
            "lower steps_offset"
        )
    return np.ascontiguousarray(ts)
