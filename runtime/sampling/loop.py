"""The reverse-diffusion loop around an anchor, classifier-free guidance and the seeded noise.

The samplers (``samplers.py``) step in whitened residual coordinates ``x = W^{-1} (y - a)``;
this module owns the map to absolute samples (``ResidualAdapter``, Eq. (local diffusion) of the
paper, docs/paper.md), the loop both the onnxruntime pipeline and the torch reference run
(``residual_sample``), the guidance rule and the noise convention. Array-agnostic like the
samplers: numpy arrays and torch tensors alike.
"""

from __future__ import annotations

from typing import Any, Callable, Generic

import numpy as np

from ..errors import InputError
from .samplers import A, Sampler

__all__ = [
    "initial_sample", "sample_loop", "ResidualAdapter", "make_w_diag", "residual_sample", "guidance_copies",
    "classifier_free_guidance", "seeded_noise",
]


def initial_sample(sigma_max: float, z: A) -> A:
    """``x_T = sigma_max * z`` in whitened coordinates (i.e. ``y_T = anchor + sigma W z``)."""
    return float(sigma_max) * z


def sample_loop(
    denoise: Callable[[A, int], A],
    x_T: A,
    sampler: Sampler,
    noise_fn: Callable[[int, Any], A] | None = None,
    callback: Callable[[int, int], None] | None = None,
) -> A:
    """Run the reverse chain over ``sampler.timesteps`` and return ``x0`` (whitened).

    Args:
        denoise: ``denoise(x_t, t) -> eps`` in whitened coordinates (STYLE #1); ``t`` is a
            Python int.
        x_T: start sample, e.g. :func:`initial_sample` ``(sampler.init_noise_sigma, z)``.
        sampler: a sampler from :func:`make_sampler`; it is reset first.
        noise_fn: ``noise_fn(step_index, shape) -> noise`` of ``x``'s array type; called only
            for steps that need noise (stochastic samplers). Array-agnostic (numpy or torch).
        callback: ``callback(steps_done, steps_total)`` after every step (progress), as
            k-diffusion's samplers take one.
    """
    sampler.reset()
    x = x_T
    for i, t in enumerate(sampler.timesteps.tolist()):
        eps = denoise(x, int(t))
        noise = None
        if sampler.needs_noise(t):
            if noise_fn is None:
                raise InputError(
                    f"sampler {sampler.config.name!r} is stochastic at step {i}; pass noise_fn"
                )
            noise = noise_fn(i, x.shape)  # type: ignore[attr-defined]
        x = sampler.step(eps, t, x, noise).prev_sample
        if callback is not None:
            callback(i + 1, sampler.num_steps)
    return x


def make_w_diag(num_semantic: int, sigma_p: float = 1.0, sigma_s: float = 0.2) -> np.ndarray:
    """Diagonal of ``W = diag(sigma_p I_3, sigma_s I_C)`` of Eq. (local diffusion): [3 + C]."""
    if num_semantic < 0:
        raise InputError(f"num_semantic must be >= 0, got {num_semantic}")
    return np.concatenate([np.full(3, sigma_p), np.full(num_semantic, sigma_s)]).astype(np.float64)


class ResidualAdapter(Generic[A]):
    """Maps absolute samples ``y`` to whitened residuals ``x = W^{-1} (y - anchor)``.

    ``anchor`` ([N, 3 + C] or [B, N, 3 + C]) and ``w_diag`` ([3 + C]) must be of the same array
    type as the samples (numpy arrays for the runtime, torch tensors for the reference); they
    broadcast on the last axis. Only ``+``, ``-``, ``*``, ``/`` are used.
    """

    def __init__(self, anchor: A, w_diag: A) -> None:
        self.anchor = anchor  # [N, 3 + C]
        self.w_diag = w_diag  # [3 + C]

    def to_whitened(self, y: A) -> A:
        """``x = (y - anchor) / w``."""
        return (y - self.anchor) / self.w_diag  # type: ignore[operator]

    def from_whitened(self, x: A) -> A:
        """``y = anchor + w * x``."""
        return self.anchor + self.w_diag * x  # type: ignore[operator]

    def wrap(self, raw_denoise: Callable[[A, int], A]) -> Callable[[A, int], A]:
        """Turn ``raw_denoise(y_t, t) -> eps`` (absolute coordinates, unit noise) into the
        whitened ``denoise(x_t, t) -> eps``. The unit noise is the same in both coordinates:
        ``y_t - y = sigma_t W eps  <=>  x_t - x_0 = sigma_t eps``."""

        def denoise(x_t: A, t: int) -> A:
            return raw_denoise(self.from_whitened(x_t), t)

        return denoise


def residual_sample(
    raw_denoise: Callable[[A, int], A],
    anchor: A,
    z: A,
    sampler: Sampler,
    w_diag: A,
    noise_fn: Callable[[int, Any], A] | None = None,
    callback: Callable[[int, int], None] | None = None,
) -> A:
    """The whole reverse process around an anchor, for numpy arrays or torch tensors alike.

    ``y_T = anchor + sigma_max W z``; each step calls ``raw_denoise(y_t, t) -> eps`` on absolute
    samples through :class:`ResidualAdapter`; returns ``y_0 = anchor + W x_0``. The onnxruntime
    pipeline and the torch reference (``diffssc.diffusion.reference_sample``) both run this
    function, so the two loops are the same code.
    """
    adapter = ResidualAdapter(anchor, w_diag)
    x_T = initial_sample(sampler.init_noise_sigma, z)
    x_0 = sample_loop(adapter.wrap(raw_denoise), x_T, sampler, noise_fn, callback)
    return adapter.from_whitened(x_0)


def guidance_copies(weight: float) -> int:
    """Copies of the points one guided denoiser call runs: 1 (guidance off, ``w = 1``) or 2."""
    return 1 if float(weight) == 1.0 else 2


def classifier_free_guidance(
    batched_eps: Callable[[A, int, int], A], weight: float
) -> Callable[[A, int], A]:
    """``raw_denoise(y_t, t) -> eps`` with classifier-free guidance (LiDiff), for any net.

    ``batched_eps(y_t, t, copies)`` runs the net once on ``copies`` stacked copies of the points
    (copy 0 conditioned, copy 1 on the NULL condition) and returns ``[copies N, 3 + C]``; the
    adapter combines them as ``eps_u + w (eps_c - eps_u)``. The onnxruntime pipeline and the
    torch reference both wrap their net call in it, so the guidance rule exists once.
    """
    copies = guidance_copies(weight)

    def raw_denoise(y_t: A, t: int) -> A:
        eps = batched_eps(y_t, t, copies)  # [copies N, 3 + C]
        if copies == 1:
            return eps
        n = y_t.shape[0]  # type: ignore[attr-defined]
        eps_c, eps_u = eps[:n], eps[n:]  # type: ignore[index]
        return eps_u + weight * (eps_c - eps_u)  # type: ignore[operator]

    return raw_denoise


def seeded_noise(seed: int) -> tuple[Callable[[Any], np.ndarray], Callable[[int, Any], np.ndarray]]:
    """The noise convention of a completion with ``seed`` (float64 numpy arrays):
    start noise ``z = default_rng(seed)``, step ``i`` noise ``default_rng([seed, i + 1])``.
    Shared by the runtime and the torch reference so both see identical noise."""

    def start(shape: Any) -> np.ndarray:
        return np.random.default_rng(seed).standard_normal(tuple(shape))

    def step(i: int, shape: Any) -> np.ndarray:
        return np.random.default_rng([seed, i + 1]).standard_normal(tuple(shape))

    return start, step
