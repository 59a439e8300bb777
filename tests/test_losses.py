"""Eq. (regularization): every term equals an independent numpy computation; skew sign/scale."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from diffssc.losses import LossConfig, diffusion_loss, moments
from diffssc_runtime.errors import InputError


def _np_moments(a: np.ndarray) -> tuple[float, float, float]:
    a = a.ravel().astype(np.float64)
    m = a.sum() / a.size
    sd = np.sqrt(((a - m) ** 2).sum() / a.size)
    return m, sd, ((a - m) ** 3).sum() / a.size / sd**3


@pytest.mark.parametrize("shape", [(50, 23), (2, 40, 8)])
def test_terms_match_numpy(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    pred = rng.gamma(2.0, 1.0, shape) - 1.5  # skewed, non-unit
    true = rng.standard_normal(shape)
    cfg = LossConfig(lambda_p=5.0, lambda_s=4.0)
    terms = diffusion_loss(torch.from_numpy(pred), torch.from_numpy(true), cfg)
    pm, ps, _ = _np_moments(pred[..., :3])
    sm, ss, sk = _np_moments(pred[..., 3:])
    expect = {
        "l2": ((pred - true) ** 2).mean(),
        "p_mean": pm**2, "p_var": (ps - 1) ** 2,
        "s_mean": sm**2, "s_var": (ss - 1) ** 2, "s_skew": sk**2,
    }
    expect["total"] = expect["l2"] + 5.0 * (expect["p_mean"] + expect["p_var"]) + 4.0 * (
        expect["s_mean"] + expect["s_var"] + expect["s_skew"])
    got = terms.to_floats()
    assert set(got) == set(expect)
    for k, v in expect.items():
        assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k


def test_skewness_sign_and_scale() -> None:
    g = torch.Generator().manual_seed(0)
    e = torch.empty(400_000, dtype=torch.float64).exponential_(generator=g)
    _, std, skew = moments(e)
    assert float(skew) == pytest.approx(2.0, abs=0.05)
    assert float(std) == pytest.approx(1.0, abs=0.01)
    assert float(moments(-e)[2]) == pytest.approx(-2.0, abs=0.05)
    assert abs(float(moments(torch.randn(400_000, generator=g, dtype=torch.float64))[2])) < 0.02


def test_unit_gaussian_prediction_has_tiny_regularisers_and_grads_flow() -> None:
    g = torch.Generator().manual_seed(1)
    true = torch.randn(20_000, 23, generator=g)
    pred = true.clone().requires_grad_(True)
    t = diffusion_loss(pred, true)
    f = t.to_floats()
    assert f["l2"] == 0.0
    for k in ("p_mean", "p_var", "s_mean", "s_var", "s_skew"):
        assert f[k] < 1e-3, k
    t.total.backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_loss_config_and_shapes() -> None:
    cfg = LossConfig(1.0, 2.0)
    assert LossConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(InputError, match="unknown LossConfig keys"):
        LossConfig.from_dict({"lambda": 1})
    with pytest.raises(InputError, match="one shape"):
        diffusion_loss(torch.zeros(4, 3), torch.zeros(4, 3))
