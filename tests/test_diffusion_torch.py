"""Torch side: tables built from the numpy schedule, Eq. (local diffusion) statistically and
exactly vs numpy, the one-hot -> logit map, and numpy-vs-torch parity of whole sampler loops."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
import torch

from diffssc.diffusion import DiffusionConfig, LocalAnisotropicDiffusion, LogitMapConfig, reference_sample
from diffssc_runtime.errors import InputError
from diffssc_runtime.sampling.loop import ResidualAdapter, initial_sample, sample_loop
from diffssc_runtime.sampling.samplers import SamplerConfig, make_sampler
from diffssc_runtime.sampling.schedules import SCHEDULE_NAMES, NoiseSchedule, ScheduleConfig

C = 20


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_training_process_is_the_runtime_schedule(name: str) -> None:
    diff = LocalAnisotropicDiffusion(DiffusionConfig(schedule=ScheduleConfig(name)))
    np.testing.assert_array_equal(diff.schedule.sigmas, NoiseSchedule(ScheduleConfig(name)).sigmas)
    np.testing.assert_array_equal(diff.w_diag, [1.0] * 3 + [0.2] * C)


@pytest.mark.parametrize("t", [0, 250, 999])
def test_forward_process_statistics(t: int) -> None:
    """Eq. (local diffusion) on torch tensors: y_t - y has mean 0 and std sqrt(1 - abar_t) sigma_{p|s}."""
    diff = LocalAnisotropicDiffusion()
    g = torch.Generator().manual_seed(t)
    n = 40_000
    y = torch.randn(n, 3 + C, generator=g, dtype=torch.float64) * 5.0  # [N, 3 + C]
    eps = torch.randn(y.shape, generator=g, dtype=torch.float64)
    d = diff.schedule.add_noise(y, t, eps, torch.from_numpy(diff.w_diag)) - y  # [N, 3 + C]
    sig = float(np.sqrt(1.0 - diff.schedule.alphas_cumprod[t]))
    expect = sig * np.array([1.0] * 3 + [0.2] * C)
    assert np.all(np.abs(d.mean(0).numpy()) < 5 * expect / np.sqrt(n))  # 5 standard errors
    np.testing.assert_allclose(d.std(0).numpy(), expect, rtol=0.02)


def test_add_noise_torch_equals_numpy_and_per_point_timesteps() -> None:
    diff = LocalAnisotropicDiffusion()
    rng = np.random.default_rng(0)
    y, eps = rng.standard_normal((2, 50, 3 + C))  # [N, 3 + C] each
    w = diff.w_diag
    out_t = diff.schedule.add_noise(torch.from_numpy(y), 900, torch.from_numpy(eps), torch.from_numpy(w))
    np.testing.assert_array_equal(out_t.numpy(), diff.schedule.add_noise(y, 900, eps, w))
    t_p = rng.integers(0, 1000, 50)  # per point [N]
    out_p = diff.schedule.add_noise(y, t_p, eps, w)
    for i in (0, 17, 49):  # each row at its own timestep, by the closed form
        np.testing.assert_allclose(out_p[i], y[i] + np.sqrt(1 - diff.schedule.alphas_cumprod[t_p[i]]) * w * eps[i],
                                   rtol=0, atol=1e-14)
    with pytest.raises(InputError, match="out of range"):
        diff.schedule.add_noise(y, 1000, eps, w)
    with pytest.raises(InputError, match="out of range"):
        diff.schedule.add_noise(y, np.full(50, -1), eps, w)


def test_diffusion_config_round_trip() -> None:
    cfg = DiffusionConfig(ScheduleConfig("sigmoid"), num_classes=7, sigma_s=0.3,
                          logit_map=LogitMapConfig(0.05, True))
    back = DiffusionConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    with pytest.raises(InputError, match="unknown DiffusionConfig keys"):
        DiffusionConfig.from_dict({"sigma": 1.0})


# -- numpy vs torch: the same sampler classes drive both array types --------------------------

CASES: list[dict[str, Any]] = [
    {"name": "ddpm"},
    {"name": "ddim", "eta": 0.0},
    {"name": "ddim", "eta": 0.7},
    {"name": "dpmsolver++", "algorithm": "dpmsolver++"},
    {"name": "dpmsolver++", "algorithm": "sde-dpmsolver++"},
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c.values())))
def test_numpy_and_torch_loops_identical(case: dict[str, Any]) -> None:
    sched = NoiseSchedule()
    diff = LocalAnisotropicDiffusion(DiffusionConfig(num_classes=4))
    rng = np.random.default_rng(0)
    n, d, steps = 30, 3 + 4, 12
    anchor = rng.normal(0, 5, (n, d))  # [N, 3 + C]
    z = rng.standard_normal((n, d))
    noises = rng.standard_normal((steps, n, d))
    cfg = SamplerConfig(steps=steps, **case)

    def raw_np(y_t: np.ndarray, t: int) -> np.ndarray:  # elementwise toy model (no BLAS)
        return 0.3 * y_t + 0.01 * y_t * y_t - 0.05 * (t / 1000.0)

    def raw_torch(y_t: torch.Tensor, t: int) -> torch.Tensor:
        return 0.3 * y_t + 0.01 * y_t * y_t - 0.05 * (t / 1000.0)

    adapter = ResidualAdapter(anchor, diff.w_diag)
    smp_np = make_sampler(sched, cfg)
    x0 = sample_loop(adapter.wrap(raw_np), initial_sample(smp_np.init_noise_sigma, z), smp_np,
                     lambda i, shape: noises[i])
    y_np = adapter.from_whitened(x0)

    y_t = reference_sample(raw_torch, torch.from_numpy(anchor), torch.from_numpy(z),
                           diff.make_sampler(cfg), diff.w_diag,
                           lambda i, shape: torch.from_numpy(noises[i]))
    assert isinstance(y_t, torch.Tensor) and y_t.dtype == torch.float64
    np.testing.assert_allclose(y_t.numpy(), y_np, rtol=0, atol=1e-12)


def test_reference_sample_oracle_torch() -> None:
    """The torch reference with an oracle denoiser recovers y (float64 and float32)."""
    diff = LocalAnisotropicDiffusion()
    g = torch.Generator().manual_seed(3)
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 1e-4)):
        y = torch.randn(100, 3 + C, generator=g, dtype=torch.float64).to(dtype) * 3
        anchor = y + torch.randn(y.shape, generator=g).to(dtype)
        w = torch.from_numpy(diff.w_diag).to(dtype)
        raw = lambda y_t, t: (y_t - y) / (diff.schedule.sigma(t) * w)  # noqa: E731
        out = reference_sample(raw, anchor, torch.randn(y.shape, generator=g).to(dtype),
                               diff.make_sampler(SamplerConfig(name="dpmsolver++", steps=10)), diff.w_diag)
        assert out.dtype == dtype
        assert float((out - y).abs().max()) < tol
