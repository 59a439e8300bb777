"""Schedules: each matches its formula (independent scalar expressions), values worked out by
hand at a few timesteps, abar is monotone, config round-trips, truncation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from diffssc_runtime.errors import InputError
from diffssc_runtime.sampling.schedules import SCHEDULE_NAMES, NoiseSchedule, ScheduleConfig

T, B0, BT = 1000, 3.5e-5, 0.007


def _reference_betas(name: str) -> list[float]:
    """Scalar, loop-based re-statement of each formula (no vectorised code shared)."""
    out = []
    for i in range(T):
        if name == "linear":
            out.append(B0 + (BT - B0) * i / (T - 1))
        elif name == "cosine":  # Eq. (cosine) at the paper's t = i + 1
            t = i + 1
            out.append(B0 + 0.5 * (1 + math.cos(t / T * math.pi)) * (BT - B0))
        elif name == "sigmoid":
            u = -6.0 + 12.0 * i / (T - 1)
            out.append(B0 + (BT - B0) / (1.0 + math.exp(-u)))
        elif name == "cosine_nichol":
            f = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
            out.append(min(1 - f((i + 1) / T) / f(i / T), 0.999))
    return out


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_schedule_matches_formula(name: str) -> None:
    s = NoiseSchedule(ScheduleConfig(name))
    np.testing.assert_allclose(s.betas, _reference_betas(name), rtol=1e-12, atol=1e-15)
    abar = np.cumprod(1 - np.array(_reference_betas(name)))
    np.testing.assert_allclose(s.alphas_cumprod, abar, rtol=1e-12)
    np.testing.assert_allclose(s.sigmas, np.sqrt(1 - abar), rtol=1e-12)
    for arr in (s.betas, s.alphas, s.alphas_cumprod, s.sigmas):
        assert arr.dtype == np.float64 and arr.shape == (T,)
    assert np.all(np.diff(s.alphas_cumprod) < 0), "abar must be strictly decreasing"
    assert np.all(s.betas > 0) and np.all(s.betas < 1)


#: (schedule, T, table index t, beta_{t+1}) worked out by hand from each closed formula
#: (beta_0 = 3.5e-5, beta_T = 0.007); diffusers' ``linear`` is ``linspace(beta_0, beta_T, T)``.
HAND_BETAS = [
    ("linear", 1000, 0, 3.5e-5),
    ("linear", 1000, 333, 0.0023566666666666667),  # beta_0 + (beta_T - beta_0) / 3
    ("linear", 1000, 999, 0.007),
    ("cosine", 1000, 249, 0.005979999365482152),  # paper t = 250: cos(pi / 4) = sqrt(2) / 2
    ("cosine", 1000, 499, 0.0035175),  # paper t = 500: cos(pi / 2) = 0 -> (beta_0 + beta_T) / 2
    ("cosine", 1000, 999, 3.5e-5),  # paper t = T: cos(pi) = -1 -> beta_0
    ("sigmoid", 1001, 500, 0.0035175),  # linspace(-6, 6, 1001)[500] = 0 -> sigmoid 1/2
    ("sigmoid", 1000, 0, 3.5e-5 + 0.006965 / (1 + math.exp(6))),
    ("cosine_nichol", 1000, 999, 0.999),  # abar(1) = cos^2(pi / 2) = 0 -> capped at 0.999
]


@pytest.mark.parametrize("name,steps,t,beta", HAND_BETAS)
def test_betas_worked_out_by_hand(name: str, steps: int, t: int, beta: float) -> None:
    """``betas[t]`` equals the value worked out by hand (``HAND_BETAS``)."""
    s = NoiseSchedule(ScheduleConfig(name, num_train_timesteps=steps))
    assert s.betas[t] == pytest.approx(beta, rel=1e-12)


def test_tables_of_a_two_step_schedule_by_hand() -> None:
    """alphas, abar = cumulative product, sigma = sqrt(1 - abar): betas 0.1, 0.5."""
    s = NoiseSchedule(ScheduleConfig("linear", num_train_timesteps=2, beta_start=0.1, beta_end=0.5))
    np.testing.assert_allclose(s.betas, [0.1, 0.5], rtol=1e-15)
    np.testing.assert_allclose(s.alphas, [0.9, 0.5], rtol=1e-15)
    np.testing.assert_allclose(s.alphas_cumprod, [0.9, 0.45], rtol=1e-15)
    np.testing.assert_allclose(s.sigmas, [math.sqrt(0.1), math.sqrt(0.55)], rtol=1e-14)
    assert s.sigma(1) == pytest.approx(math.sqrt(0.55), rel=1e-14)


def test_nichol_abar_closed_form() -> None:
    """Nichol & Dhariwal: the betas telescope, so abar_t = f((t + 1) / T) / f(0) exactly
    (f(u) = cos^2((u + s) / (1 + s) pi / 2), s = 0.008) while no beta is capped."""
    s = NoiseSchedule(ScheduleConfig("cosine_nichol"))

    def f(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    for t in (0, 1, 250, 499, 998):
        abar = f((t + 1) / T) / f(0.0)
        assert s.alphas_cumprod[t] == pytest.approx(abar, rel=1e-9), t
        assert s.sigma(t) == pytest.approx(math.sqrt(1 - abar), rel=1e-9), t


def test_cosine_as_written_decreases() -> None:
    s = NoiseSchedule(ScheduleConfig("cosine"))
    assert np.all(np.diff(s.betas) <= 0) and s.betas[0] > s.betas[-1]
    assert s.betas[-1] == pytest.approx(B0, rel=1e-12)  # t = T -> beta_0
    assert s.betas[0] == pytest.approx(BT, rel=1e-4)  # t = 1 -> ~beta_T
    nichol = NoiseSchedule(ScheduleConfig("cosine_nichol"))
    assert np.all(np.diff(nichol.betas) >= 0)  # the Nichol cosine increases


def test_endpoints_linear_sigmoid() -> None:
    lin = NoiseSchedule(ScheduleConfig("linear"))
    assert lin.betas[0] == B0 and lin.betas[-1] == pytest.approx(BT, rel=1e-15)
    sig = NoiseSchedule(ScheduleConfig("sigmoid"))
    assert np.all(np.diff(sig.betas) > 0)


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_config_round_trip(name: str) -> None:
    cfg = ScheduleConfig(name, num_train_timesteps=50, beta_start=1e-4, beta_end=0.02)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert {k: d[k] for k in ("name", "num_train_timesteps", "beta_start", "beta_end")} == {
        "name": name, "num_train_timesteps": 50, "beta_start": 1e-4, "beta_end": 0.02}
    assert ScheduleConfig.from_dict(d) == cfg
    s = NoiseSchedule.from_dict(d)
    assert s.config == cfg and s.num_timesteps == 50 and s.to_dict() == d


def test_bad_config() -> None:
    with pytest.raises(InputError, match="unknown noise schedule 'cosin'"):
        ScheduleConfig("cosin")
    with pytest.raises(InputError, match="num_train_timesteps"):
        ScheduleConfig("linear", num_train_timesteps=0)
    with pytest.raises(InputError, match="beta_end"):
        ScheduleConfig("linear", beta_end=1.5)
    with pytest.raises(InputError, match="unknown ScheduleConfig keys"):
        ScheduleConfig.from_dict({"name": "linear", "T": 3})
    with pytest.raises(InputError, match="out of range"):
        NoiseSchedule().sigma(1000)


@pytest.mark.parametrize("name", SCHEDULE_NAMES)
def test_truncation_keeps_the_first_k_steps(name: str) -> None:
    """Truncated diffusion: the K-step table IS the first K rows of the T-step table."""
    full = NoiseSchedule(ScheduleConfig(name))
    cut = NoiseSchedule(ScheduleConfig(name, truncation=50))
    assert cut.num_timesteps == 50 and cut.config.num_timesteps == 50
    for a, b in ((cut.betas, full.betas), (cut.alphas_cumprod, full.alphas_cumprod), (cut.sigmas, full.sigmas)):
        assert a.shape == (50,)
        np.testing.assert_array_equal(a, b[:50])
    assert cut.sigma(49) == full.sigma(49)
    with pytest.raises(InputError, match="out of range"):
        cut.sigma(50)
    assert ScheduleConfig.from_dict(cut.config.to_dict()) == cut.config
    assert ScheduleConfig.from_dict({"name": name}).truncation == 0  # old configs load untruncated


def test_truncation_bad_values() -> None:
    for bad in (-1, 1001, 2.5, True):
        with pytest.raises(InputError, match="truncation"):
            ScheduleConfig("cosine", truncation=bad)
