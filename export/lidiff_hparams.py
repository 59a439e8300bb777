"""The hyper-parameters a LiDiff-family checkpoint configures its import with: one table of
their types and ranges, checked where they enter (``diffssc import lidiff``, before any net is
built), with the same range as the flag that sets the same value at completion
(``diffssc_runtime.options``: ``--steps``, ``--guidance``, ``--points``).

Each refusal names the checkpoint, the key (``hyper_parameters.diff.t_steps``), the value, the
range and the fix: a flag that replaces the value, or re-saving the checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from diffssc_runtime.config_base import is_integer, is_number
from diffssc_runtime.errors import InputError
from diffssc_runtime.lidiff.pipeline import REPEATS
from diffssc_runtime.options import MAX_GUIDANCE
from diffssc_runtime.pipeline import MAX_INPUT_POINTS

__all__ = ["HPARAMS", "HParam", "MAX_TRAIN_TIMESTEPS", "RESAVE", "hparam", "section", "sentence"]

#: The largest T: the schedule's tables are ``[T]`` (LiDiff trains with 1000).
MAX_TRAIN_TIMESTEPS = 100_000
RESAVE = "re-save the checkpoint with {what} (load it in your own environment, set it, torch.save it again)"


def _number(value: float) -> str:
    """A bound in a message: integers in full (``2500000``), other numbers short (``3.5e-05``)."""
    return str(int(value)) if float(value).is_integer() and abs(value) < 1e15 else f"{value:g}"


@dataclass(frozen=True)
class HParam:
    """One hyper-parameter: its key (``section.key``), its type (``int``, ``float`` (finite) or
    ``str``), its range (``low`` / ``high``, None: unbounded; ``open``: the ends excluded), the
    flag that replaces it at import (None: none does) and, where re-saving is no fix, the fix."""

    key: str
    kind: type
    low: float | None = None
    high: float | None = None
    open: bool = False
    flag: str | None = None
    fix_note: str | None = None

    @property
    def name(self) -> str:
        return f"hyper_parameters.{self.key}"

    def allowed(self) -> str:
        """The range in words: ``an integer in [1, 100000]``, ``a finite number in (0, 1)``."""
        what = {int: "an integer", float: "a finite number", str: "a string"}[self.kind]
        if self.low is not None and self.low == self.high:
            return f"{what} equal to {_number(self.low)}"
        if self.low is not None and self.high is not None:
            a, b = "()" if self.open else "[]"
            return f"{what} in {a}{_number(self.low)}, {_number(self.high)}{b}"
        if self.low is not None:
            return f"{what} {'>' if self.open else '>='} {_number(self.low)}"
        return what

    def holds(self, value: Any) -> bool:
        """Whether ``value`` is of the type and in the range (a bool is no number)."""
        if self.kind is str:
            return isinstance(value, str)
        if not (is_integer(value) if self.kind is int else is_number(value) and _finite(value)):
            return False
        below = self.low is not None and (value <= self.low if self.open else value < self.low)
        above = self.high is not None and (value >= self.high if self.open else value > self.high)
        return not (below or above)

    def fix(self, default: Any = None) -> str:
        """What to do about a refused value (``default``: the value the import would take)."""
        if self.fix_note:
            return self.fix_note
        usual = "" if default is None else f"; LiDiff's is {default!r}"
        resave = RESAVE.format(what=f"a valid value{usual}")
        return f"Pass {self.flag} to diffssc import lidiff, or {resave}" if self.flag else sentence(resave)

    def within(self, low: float | None = None, high: float | None = None) -> "HParam":
        """The entry with a bound that depends on another value (``s_steps <= T``)."""
        return replace(self, low=self.low if low is None else low, high=self.high if high is None else high)

    def check(self, value: Any, path: Path, default: Any = None) -> Any:
        """``value`` of this key in the checkpoint ``path`` as a Python ``kind``, refused unless it
        :meth:`holds` (``default``: the value the import takes where the key is absent)."""
        if not self.holds(value):
            raise InputError(f"{path}: {self.name} = {value!r}; it must be {self.allowed()}. {self.fix(default)}")
        return self.kind(value)

    def check_flag(self, value: Any, flag: str, note: str = "") -> Any:
        """``value`` of the flag ``flag`` that replaces this key, in the same range."""
        if not self.holds(value):
            raise InputError(f"{flag} must be {self.allowed()}{note}, got {value!r}")
        return value


def sentence(text: str) -> str:
    """``text`` with its first letter capitalized (the rest unchanged: ``LiDiff`` stays)."""
    return text[:1].upper() + text[1:]


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond every float
        return False


#: Every hyper-parameter the import reads (the refinement checkpoint's ``train.up_factor``
#: included). Bounds that depend on another value are given where it is read (``within``):
#: ``s_steps`` at most ``t_steps``; ``data.max_range`` above the pipeline's ``min_range`` and
#: within the voxel keys' reach; ``data.resolution`` LiDiff's 0.05 m; ``model.out_dim`` and
#: ``train.up_factor`` must also match the state dict's shapes (``lidiff_export``).
HPARAMS: dict[str, HParam] = {p.key: p for p in (
    HParam("diff.t_steps", int, 1, MAX_TRAIN_TIMESTEPS),
    HParam("diff.s_steps", int, 1, flag="--steps S (1 <= S <= T)"),  # --steps: 1 <= S <= T
    HParam("diff.beta_start", float, 0.0, 1.0, open=True),
    HParam("diff.beta_end", float, 0.0, 1.0, open=True),
    HParam("diff.beta_func", str),
    HParam("train.uncond_w", float, 0.0, MAX_GUIDANCE, flag=f"--guidance W (0 <= W <= {MAX_GUIDANCE:g})"),
    # --points at completion: at least --repeats (10); LiDiff's pipeline samples num_points / 10
    # points of a scan, and a scan the toolkit completes has at most MAX_INPUT_POINTS
    HParam("data.num_points", int, REPEATS, REPEATS * MAX_INPUT_POINTS),
    HParam("data.max_range", float, 0.0, open=True),
    HParam("data.resolution", float, fix_note="The import supports LiDiff's voxel size only (its nets are trained "
                                              "at that resolution)."),
    HParam("model.out_dim", int, 1),
    HParam("train.up_factor", int, 1),
)}


def section(hp: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    """The section ``name`` of the hyper-parameters (``{}`` when absent), refused unless a dict."""
    value = hp.get(name)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{path}: hyper_parameters.{name} = {value!r} ({type(value).__name__}), not a section of "
                         "named values. " + sentence(RESAVE.format(what=f"hyper_parameters.{name} a dict")))
    return value


def hparam(hp: dict[str, Any], key: str, path: Path, default: Any = None, *, low: float | None = None,
           high: float | None = None) -> Any:
    """The checked value of ``key`` (``"diff.t_steps"``) in the hyper-parameters ``hp`` of the
    checkpoint ``path``; ``default`` where it is absent (None: None, unchecked); ``low`` / ``high``:
    bounds that depend on other values."""
    sec, name = key.split(".")
    value = section(hp, sec, path).get(name)
    if value is None:
        return default
    return HPARAMS[key].within(low, high).check(value, path, default)
