"""Torch side: tables built from the numpy schedule, Eq. (local diffusion) statistically and
exactly vs numpy, the one-hot -> logit map, and numpy-vs-torch parity of whole sampler loops."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
import torch

from diffssc.diffusion import (
    DiffusionConfig,
    LocalAnisotropicDiffusion,
    LogitMapConfig,
    logits_to_probs,
    onehot_to_logits,
    reference_sample,
)
from diffssc_runtime.errors import InputError
from diffssc_runtime.samplers import (
    ResidualAdapter,
    SamplerConfig,
    forward_noise,
    initial_sample,
    make_sampler,
    sample_loop,
)
from diffssc_runtime.schedules import SCHEDULE_NAMES, NoiseSchedule, ScheduleConfig

C = 20


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_tables_come_from_numpy(name: str) -> None:
    diff = LocalAnisotropicDiffusion(DiffusionConfig(schedule=ScheduleConfig(name)))
    s = NoiseSchedule(ScheduleConfig(name))
    for key in ("betas", "alphas_cumprod", "sigmas"):
        t = getattr(diff, key)
        assert t.dtype == torch.float64
        np.testing.assert_array_equal(t.numpy(), getattr(s, key))
    np.testing.assert_array_equal(diff.w_diag.numpy(), [1.0] * 3 + [0.2] * C)


@pytest.mark.parametrize("t", [0, 250, 999])
def test_forward_process_statistics(t: int) -> None:
    """Eq. (local diffusion): y_t - y has mean 0 and std sqrt(1 - abar_t) sigma_{p|s}."""
    diff = LocalAnisotropicDiffusion()
    g = torch.Generator().manual_seed(t)
    n = 40_000
    y = torch.randn(n, 3 + C, generator=g, dtype=torch.float64) * 5.0  # [N, 3 + C]
    eps = torch.randn(y.shape, generator=g, dtype=torch.float64)
    d = diff.q_sample(y, t, eps) - y  # [N, 3 + C]
    sig = float(np.sqrt(1.0 - diff.schedule.alphas_cumprod[t]))
    expect = sig * np.array([1.0] * 3 + [0.2] * C)
    assert np.all(np.abs(d.mean(0).numpy()) < 5 * expect / np.sqrt(n))  # 5 standard errors
    np.testing.assert_allclose(d.std(0).numpy(), expect, rtol=0.02)


def test_q_sample_per_sample_and_per_point_match_numpy() -> None:
    diff = LocalAnisotropicDiffusion()
    g = torch.Generator().manual_seed(0)
    y = torch.randn(2, 50, 3 + C, generator=g, dtype=torch.float64)  # [B, N, 3 + C]
    eps = torch.randn(y.shape, generator=g, dtype=torch.float64)
    t_b = torch.tensor([3, 900])  # per sample [B]
    out = diff.q_sample(y, t_b, eps)
    for b in range(2):
        ref = forward_noise(y[b].numpy(), int(t_b[b]), eps[b].numpy(), diff.schedule, diff.w_diag_np)
        np.testing.assert_allclose(out[b].numpy(), ref, rtol=0, atol=1e-14)
    t_p = diff.sample_timesteps((2, 50), generator=g)  # per point [B, N]
    assert int(t_p.min()) >= 0 and int(t_p.max()) <= 999
    out_p = diff.q_sample(y, t_p, eps)
    ref_p = forward_noise(y.numpy(), t_p.numpy(), eps.numpy(), diff.schedule, diff.w_diag_np)
    np.testing.assert_allclose(out_p.numpy(), ref_p, rtol=0, atol=1e-14)
    out32 = diff.q_sample(y.float(), t_b, eps.float())
    assert out32.dtype == torch.float32
    with pytest.raises(InputError, match="do not fit"):
        diff.q_sample(y, torch.tensor([1, 2, 3]), eps)
    with pytest.raises(InputError, match="out of range"):
        diff.q_sample(y, 1000, eps)
    with pytest.raises(InputError, match="shape"):
        diff.q_sample(y[..., :5], 1, eps[..., :5])


def test_onehot_to_logits() -> None:
    labels = torch.tensor([0, 3, 19, 3])
    logits = onehot_to_logits(labels, C, smoothing=0.1, dtype=torch.float64)  # [4, C]
    assert logits.shape == (4, C)
    p = logits_to_probs(logits)
    expect = 0.1 / C + 0.9 * torch.nn.functional.one_hot(labels, C).double()
    torch.testing.assert_close(p, expect, rtol=0, atol=1e-12)
    assert float(logits[1, 3]) == pytest.approx(np.log(0.905))
    assert float(logits[1, 0]) == pytest.approx(np.log(0.005))
    centred = onehot_to_logits(labels, C, smoothing=0.1, center=True, dtype=torch.float64)
    torch.testing.assert_close(centred.mean(-1), torch.zeros(4, dtype=torch.float64))
    torch.testing.assert_close(logits_to_probs(centred), p)
    diff = LocalAnisotropicDiffusion(DiffusionConfig(logit_map=LogitMapConfig(smoothing=0.2)))
    assert float(logits_to_probs(diff.onehot_to_logits(labels))[0, 0]) == pytest.approx(0.81, rel=1e-6)
    with pytest.raises(InputError):
        onehot_to_logits(torch.tensor([20]), C)
    with pytest.raises(InputError):
        LogitMapConfig(smoothing=0.0)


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

    adapter = ResidualAdapter(anchor, diff.w_diag_np)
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
        w = diff.w_diag.to(dtype)
        raw = lambda y_t, t: (y_t - y) / (float(diff.sigmas[t]) * w)  # noqa: E731
        out = reference_sample(raw, anchor, torch.randn(y.shape, generator=g).to(dtype),
                               diff.make_sampler(SamplerConfig(name="dpmsolver++", steps=10)), diff.w_diag)
        assert out.dtype == dtype
        assert float((out - y).abs().max()) < tol
