"""One denoiser call over moving points, for the onnxruntime pipeline and the torch reference alike.

At every sampler step the points move, so the net's index inputs are rebuilt from them
(``sparse.denoiser_inputs`` over the condition index of the scan); with classifier-free guidance
the conditioned and the NULL copies run as one batch sharing one kernel-map build, combined by
``loop.classifier_free_guidance``. Only the net call is the backend's: ``run(y_t, t, copies,
maps) -> eps`` stacks the copies in its own array type and feeds its net (an onnxruntime session
in ``Pipeline.raw_denoiser``, the torch module in ``diffssc.models.denoiser.DenoiserAdapter``).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Generic

import numpy as np

from ..sparse.denoiser_inputs import ConditionIndex, denoiser_inputs
from ..sparse.pyramid import PyramidLayout
from .loop import classifier_free_guidance
from .samplers import A


class GuidedDenoiser(Generic[A]):
    """``raw_denoise(y_t, t) -> eps`` on absolute samples ``[N, 3 + C]`` of one net.

    Args:
        run: ``run(y_t, t, copies, maps) -> eps [copies N, 3 + C]``: the net on ``copies``
            stacked copies of ``y_t`` (conditioned first, then NULL) with the index inputs ``maps``.
        cond: the scan's condition index (``condition_inputs``).  layout: the denoiser's.
        guidance: the weight ``w`` (1 = one copy, no guidance).  batch: ``[N]`` scan ids or None.
        to_numpy: the xyz of the backend's samples as numpy (None: they are numpy already).
        timer: ``{"numpy_s", net_key}`` accumulate the seconds of the index build and of ``run``.
    """

    def __init__(self, run: Callable[[A, int, int, dict[str, np.ndarray]], A], cond: ConditionIndex,
                 layout: PyramidLayout, guidance: float = 1.0, batch: np.ndarray | None = None,
                 to_numpy: Callable[[Any], np.ndarray] | None = None, timer: dict[str, float] | None = None,
                 net_key: str = "net_s") -> None:
        self.run, self.cond, self.layout, self.batch = run, cond, layout, batch
        self.guidance, self.to_numpy, self.net_key = float(guidance), to_numpy, net_key
        self.timer = timer if timer is not None else {}
        self._guided = classifier_free_guidance(self.batched_eps, self.guidance)

    def batched_eps(self, y_t: A, t: int, copies: int) -> A:
        """The net on ``copies`` stacked copies of ``y_t``: ``[copies N, 3 + C]``."""
        t0 = time.perf_counter()
        xyz = y_t[:, :3]  # type: ignore[index]
        maps = denoiser_inputs(xyz if self.to_numpy is None else self.to_numpy(xyz), self.cond, self.layout,
                               self.batch, copies)
        t1 = time.perf_counter()
        eps = self.run(y_t, t, copies, maps)
        self.timer["numpy_s"] = self.timer.get("numpy_s", 0.0) + (t1 - t0)
        self.timer[self.net_key] = self.timer.get(self.net_key, 0.0) + (time.perf_counter() - t1)
        return eps

    def __call__(self, y_t: A, t: int) -> A:
        return self._guided(y_t, t)
