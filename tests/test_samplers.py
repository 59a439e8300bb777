"""Samplers (numpy): timestep spacing, oracle recovery through the ResidualAdapter, Gaussian
analytic checks of the VE derivation, equivalences, config round-trip, golden loops, bad input.
numpy-vs-torch parity lives in test_diffusion_torch.py."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from diffssc_runtime.errors import InputError
from diffssc_runtime.sampling.loop import ResidualAdapter, initial_sample, make_w_diag, sample_loop
from diffssc_runtime.sampling.samplers import DPM_ALGORITHMS, SamplerConfig, make_sampler
from diffssc_runtime.sampling.schedules import SCHEDULE_NAMES, NoiseSchedule, ScheduleConfig
from diffssc_runtime.sampling.timesteps import make_timesteps

C = 5  # semantic channels in the toy clouds
CASES: list[dict[str, Any]] = [
    {"name": "ddpm"},
    {"name": "ddim", "eta": 0.0},
    {"name": "ddim", "eta": 0.5},
    {"name": "dpmsolver++", "algorithm": "dpmsolver++"},
    {"name": "dpmsolver++", "algorithm": "sde-dpmsolver++"},
]


def _ids(case: dict[str, Any]) -> str:
    return "-".join(str(v) for v in case.values())


def _noise_fn(seed: int):
    rng = np.random.default_rng(seed)
    return lambda i, shape: rng.standard_normal(shape)


# -- timesteps --------------------------------------------------------------------------------


def test_spacing_matches_diffusers_semantics() -> None:
    assert make_timesteps(1000, 10, "leading").tolist() == list(range(900, -1, -100))
    assert make_timesteps(1000, 10, "leading", steps_offset=1).tolist() == list(range(901, 0, -100))
    assert make_timesteps(1000, 10, "trailing").tolist() == list(range(999, 0, -100))
    assert make_timesteps(1000, 10, "linspace").tolist() == [999, 888, 777, 666, 555, 444, 333, 222, 111, 0]
    assert make_timesteps(1000, 3, "trailing").tolist() == [999, 666, 332]
    for spacing in ("leading", "trailing", "linspace"):
        for S in (1, 7, 10, 333, 999, 1000):
            ts = make_timesteps(1000, S, spacing)
            assert ts.dtype == np.int64 and ts.size == S
            assert np.all(np.diff(ts) < 0) and ts.min() >= 0 and ts.max() <= 999
    assert make_timesteps(1000, 1000, "trailing").tolist() == list(range(999, -1, -1))


# -- oracle ------------------------------------------------------------------------------------


def _toy_scene(seed: int = 0, n: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = np.concatenate([rng.uniform(-20, 20, (n, 3)), rng.normal(0, 3, (n, C))], axis=1)  # [N, 3+C]
    anchor = y + np.concatenate([rng.normal(0, 2, (n, 3)), rng.normal(0, 1, (n, C))], axis=1)
    return y, anchor, make_w_diag(C, 1.0, 0.2)


@pytest.mark.parametrize("schedule", SCHEDULE_NAMES)
@pytest.mark.parametrize("steps", [1, 10, 100])
@pytest.mark.parametrize("case", CASES, ids=_ids)
def test_oracle_recovers_y(schedule: str, steps: int, case: dict[str, Any]) -> None:
    """A denoiser returning the true unit noise lets every sampler return y (Eq. local diffusion
    inverted through the ResidualAdapter with a nonzero anchor and W = diag(1,1,1,0.2,...))."""
    sched = NoiseSchedule(ScheduleConfig(schedule))
    y, anchor, w = _toy_scene()
    adapter = ResidualAdapter(anchor, w)
    sampler = make_sampler(sched, SamplerConfig(steps=steps, **case))

    def raw_oracle(y_t: np.ndarray, t: int) -> np.ndarray:  # absolute coords -> unit noise
        return (y_t - y) / (sched.sigma(t) * w)

    z = np.random.default_rng(1).standard_normal(y.shape)
    x_T = initial_sample(sampler.init_noise_sigma, z)
    x_0 = sample_loop(adapter.wrap(raw_oracle), x_T, sampler, _noise_fn(2))
    np.testing.assert_allclose(adapter.from_whitened(x_0), y, atol=1e-4, rtol=0)
    assert np.abs(adapter.from_whitened(x_0) - y).max() < 1e-9


@pytest.mark.parametrize("steps", [1, 10, 50])
@pytest.mark.parametrize("case", CASES, ids=_ids)
def test_oracle_recovers_y_truncated(steps: int, case: dict[str, Any]) -> None:
    """Truncated diffusion (K = 50 of T = 1000): every sampler starts at sigma_{K-1} and still
    inverts Eq. (local diffusion) exactly; S > K is refused."""
    sched = NoiseSchedule(ScheduleConfig("cosine", truncation=50))
    y, anchor, w = _toy_scene()
    adapter = ResidualAdapter(anchor, w)
    sampler = make_sampler(sched, SamplerConfig(steps=steps, **case))
    assert sampler.init_noise_sigma == pytest.approx(sched.sigma(49), rel=1e-12)
    assert int(np.max(sampler.timesteps)) == 49

    def raw_oracle(y_t: np.ndarray, t: int) -> np.ndarray:
        return (y_t - y) / (sched.sigma(t) * w)

    z = np.random.default_rng(1).standard_normal(y.shape)
    x_0 = sample_loop(adapter.wrap(raw_oracle), initial_sample(sampler.init_noise_sigma, z), sampler, _noise_fn(2))
    assert np.abs(adapter.from_whitened(x_0) - y).max() < 1e-9
    with pytest.raises(InputError, match="steps"):
        make_sampler(sched, SamplerConfig(steps=51, **case))


@pytest.mark.parametrize("schedule", SCHEDULE_NAMES)
def test_ddim_oracle_trajectory_stays_on_the_marginal(schedule: str) -> None:
    """DDIM(eta=0) with the oracle keeps x_t = x_0 + sigma_t eps_0 at every step."""
    sched = NoiseSchedule(ScheduleConfig(schedule))
    y, anchor, w = _toy_scene(3)
    adapter = ResidualAdapter(anchor, w)
    sampler = make_sampler(sched, SamplerConfig(name="ddim", steps=10))
    eps0 = np.random.default_rng(4).standard_normal(y.shape)
    x0 = adapter.to_whitened(y)
    x = x0 + sampler.init_noise_sigma * eps0
    for i, t in enumerate(sampler.timesteps):
        out = sampler.step(eps0, t, x)
        np.testing.assert_allclose(out.pred_original_sample, x0, atol=1e-12)
        np.testing.assert_allclose(out.prev_sample, x0 + sampler.step_sigmas[i + 1] * eps0, atol=1e-12)
        x = out.prev_sample
    # y_T of the loop is Eq. (local diffusion) at t_max with eps = z
    t_max = int(sampler.timesteps[0])
    np.testing.assert_allclose(
        adapter.from_whitened(x0 + sampler.init_noise_sigma * eps0),
        sched.add_noise(y, t_max, eps0, w),
        atol=1e-12,
    )


# -- Gaussian data: exact E[eps | x_t] checks the VE derivation beyond the oracle -------------

MU, SD = 0.7, 0.3


def _gauss_denoiser(sched: NoiseSchedule):
    def denoise(x: np.ndarray, t: int) -> np.ndarray:  # E[eps | x_t] for x_0 ~ N(MU, SD^2)
        s = sched.sigma(t)
        return s * (x - MU) / (SD**2 + s**2)

    return denoise


def _flow_then_denoise(x_T: np.ndarray, sigma_T: float, sigma_min: float) -> np.ndarray:
    """Exact probability-flow map sigma_T -> sigma_min, then the final x0_hat step."""
    x_min = MU + (x_T - MU) * np.sqrt(SD**2 + sigma_min**2) / np.sqrt(SD**2 + sigma_T**2)
    return MU + (x_min - MU) * SD**2 / (SD**2 + sigma_min**2)


@pytest.mark.parametrize("name,order", [("ddim", 1), ("dpmsolver++", 2)])
def test_ode_samplers_converge_at_their_order(name: str, order: int) -> None:
    sched = NoiseSchedule(ScheduleConfig("linear"))
    z = np.random.default_rng(5).standard_normal(2000)
    errs = []
    for steps in (100, 200):
        smp = make_sampler(sched, SamplerConfig(name=name, steps=steps, timestep_spacing="linspace"))
        x_T = MU + np.sqrt(SD**2 + smp.init_noise_sigma**2) * z
        out = sample_loop(_gauss_denoiser(sched), x_T, smp)
        exact = _flow_then_denoise(x_T, smp.init_noise_sigma, float(smp.step_sigmas[-2]))
        errs.append(np.abs(out - exact).max())
    assert errs[1] < 0.03
    ratio = errs[0] / errs[1]
    assert 2**order * 0.8 < ratio < 2**order * 1.25, (errs, ratio)


@pytest.mark.parametrize(
    "case,steps",
    [({"name": "ddpm"}, 1000), ({"name": "dpmsolver++", "algorithm": "sde-dpmsolver++"}, 200)],
    ids=["ddpm", "sde-dpmsolver++"],
)
def test_stochastic_samplers_reach_the_data_distribution(case: dict[str, Any], steps: int) -> None:
    """Gaussian data N(MU, SD^2): the ancestral chain ends at std ~= SD (up to the final
    x0_hat shrink at sigma_min), which a VP step on the residual would not."""
    sched = NoiseSchedule(ScheduleConfig("linear"))
    smp = make_sampler(sched, SamplerConfig(steps=steps, **case))
    z = np.random.default_rng(6).standard_normal(40_000)
    x_T = MU + np.sqrt(SD**2 + smp.init_noise_sigma**2) * z
    out = sample_loop(_gauss_denoiser(sched), x_T, smp, _noise_fn(7))
    s_min = float(smp.step_sigmas[-2])
    expect = np.sqrt(SD**2 + s_min**2) * SD**2 / (SD**2 + s_min**2)
    assert abs(out.mean() - MU) < 0.01
    assert abs(out.std() - expect) < 0.006


# -- equivalences ------------------------------------------------------------------------------


def _run(sched: NoiseSchedule, cfg: SamplerConfig, seed: int = 0) -> np.ndarray:
    smp = make_sampler(sched, cfg)
    z = np.random.default_rng(seed).standard_normal((8, 3 + C))
    return sample_loop(lambda x, t: 0.5 * x + 0.1, initial_sample(smp.init_noise_sigma, z), smp,
                       _noise_fn(seed + 1))


def test_ddim_eta1_is_ddpm_and_sde_order1_is_ddpm() -> None:
    sched = NoiseSchedule()
    ddpm = _run(sched, SamplerConfig(name="ddpm", steps=20))
    np.testing.assert_allclose(_run(sched, SamplerConfig(name="ddim", steps=20, eta=1.0)), ddpm, atol=1e-12)
    sde1 = SamplerConfig(name="dpmsolver++", steps=20, algorithm="sde-dpmsolver++", solver_order=1)
    np.testing.assert_allclose(_run(sched, sde1), ddpm, atol=1e-12)
    ode1 = SamplerConfig(name="dpmsolver++", steps=20, solver_order=1)
    np.testing.assert_allclose(_run(sched, ode1), _run(sched, SamplerConfig(name="ddim", steps=20)), atol=1e-12)


# -- config round-trip -------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=_ids)
def test_config_round_trip_identical_steps(case: dict[str, Any]) -> None:
    sched = NoiseSchedule(ScheduleConfig("sigmoid"))
    cfg = SamplerConfig(steps=7, timestep_spacing="leading", steps_offset=1, **case)
    back = SamplerConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    sched_back = NoiseSchedule(ScheduleConfig.from_dict(json.loads(json.dumps(sched.config.to_dict()))))
    a, b = make_sampler(sched, cfg), make_sampler(sched_back, back.to_dict())
    np.testing.assert_array_equal(a.timesteps, b.timesteps)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((4, 3 + C))
    for t in a.timesteps[:3]:  # 3 steps: exercises the multistep state too
        eps, noise = rng.standard_normal(x.shape), rng.standard_normal(x.shape)
        oa, ob = a.step(eps, t, x, noise), b.step(eps, t, x, noise)
        np.testing.assert_array_equal(oa.prev_sample, ob.prev_sample)
        np.testing.assert_array_equal(oa.pred_original_sample, ob.pred_original_sample)
        x = oa.prev_sample


# -- golden numbers ----------------------------------------------------------------------------

GOLDEN: dict[str, list[float]] = {  # computed once from this code; regressions fail
    'ddpm': [-0.30521269617225655, -0.5179256391004887, 0.4775738279423029, 0.5075723104736198, 0.18874362749266482, 3.5029601625840643, -0.8478645495440311, 0.9086522113588467],
    'ddim-0.0': [-0.3249072775147399, 0.06397013814400569, 0.6476323364917209, 0.09673907738963039, 0.16084067761548193, 3.4359007802964205, -1.3260468811923924, 0.654576229536755],
    'ddim-0.5': [-0.32548962505838785, -0.22728460842049672, 0.5656293009820925, 0.30431865526678337, 0.18066513968873454, 3.449887627587372, -1.0897412062896858, 0.7888238966204015],
    'dpmsolver++-dpmsolver++': [-0.3256901687003697, 0.06739886420871677, 0.650321498619309, 0.09894118841771055, 0.16225889579572628, 3.4400018985877283, -1.323459136150298, 0.6570417024451805],
    'dpmsolver++-sde-dpmsolver++': [-0.3090218403343674, -0.4988485439928662, 0.5165421042101845, 0.4988659051268476, 0.19330542227524883, 3.4863647903351915, -0.790820741794762, 0.9234878904560424],
}


def _golden_loop(case: dict[str, Any]) -> np.ndarray:
    """5 steps, default (paper cosine) schedule, trailing spacing, fixed linear toy denoiser."""
    sched = NoiseSchedule()
    smp = make_sampler(sched, SamplerConfig(steps=5, **case))
    z = np.random.default_rng(1234).standard_normal((2, 4))
    w = np.array([[0.9, -0.2, 0.1, 0.3]])
    return sample_loop(lambda x, t: w * x + 0.05 * (t / 1000.0), initial_sample(smp.init_noise_sigma, z),
                       smp, _noise_fn(99)).ravel()


@pytest.mark.parametrize("case", CASES, ids=_ids)
def test_golden_loops(case: dict[str, Any]) -> None:
    np.testing.assert_allclose(_golden_loop(case), GOLDEN[_ids(case)], rtol=0, atol=1e-12)


# -- bad input ---------------------------------------------------------------------------------


def test_bad_input() -> None:
    sched = NoiseSchedule()
    with pytest.raises(InputError, match=r"1 <= steps <= T"):
        SamplerConfig(steps=0)
    with pytest.raises(InputError, match=r"1 <= steps <= 1000"):
        make_sampler(sched, SamplerConfig(steps=1001))
    with pytest.raises(InputError, match=r"1 <= steps <= 1000"):
        make_sampler(sched, SamplerConfig()).set_timesteps(5000)
    with pytest.raises(InputError, match="unknown sampler 'euler'"):
        SamplerConfig(name="euler")
    with pytest.raises(InputError, match="unknown timestep_spacing 'karras'"):
        SamplerConfig(timestep_spacing="karras")
    with pytest.raises(InputError, match="unknown timestep_spacing"):
        make_timesteps(1000, 10, "karras")
    with pytest.raises(InputError, match="unknown DPM-Solver algorithm"):
        SamplerConfig(name="dpmsolver++", algorithm="dpmsolver")
    with pytest.raises(InputError, match="unknown SamplerConfig keys"):
        SamplerConfig.from_dict({"name": "ddim", "num_steps": 3})
    with pytest.raises(InputError, match="steps must be an integer"):
        SamplerConfig(steps=2.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="distinct values"):
        make_timesteps(1000, 1000, "leading", steps_offset=1)
    smp = make_sampler(sched, SamplerConfig(name="ddpm", steps=10))
    x = np.zeros((3, 3 + C))
    with pytest.raises(InputError, match="needs a noise array"):
        smp.step(x, smp.timesteps[0], x)
    with pytest.raises(InputError, match="does not match sample shape"):
        smp.step(x, smp.timesteps[0], x, np.zeros((2, 3 + C)))
    with pytest.raises(InputError, match="not one of this sampler's timesteps"):
        smp.step(x, 5, x, x)
    with pytest.raises(InputError, match="pass noise_fn"):
        sample_loop(lambda x, t: x, x, smp)
    assert DPM_ALGORITHMS == ("dpmsolver++", "sde-dpmsolver++")


def test_vp_on_residual_fails_the_oracle() -> None:
    """The documented inconsistency: VP DDIM (diffusers' formulas) applied to the residual, as
    LiDiff does, does not invert Eq. (local diffusion) even with the true noise; ours does."""
    sched = NoiseSchedule()  # paper cosine
    y, anchor, w = _toy_scene(8)
    r0 = (y - anchor) / w
    eps0 = np.random.default_rng(9).standard_normal(y.shape)
    ts = make_timesteps(1000, 10, "trailing")
    abar = sched.alphas_cumprod
    r = r0 + sched.sigma(int(ts[0])) * eps0
    for i, t in enumerate(ts):
        eps = (r - r0) / sched.sigma(int(t))  # oracle for the local (VE) process
        x0_vp = (r - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
        ab_s = abar[ts[i + 1]] if i + 1 < len(ts) else 1.0
        r = np.sqrt(ab_s) * x0_vp + np.sqrt(1 - ab_s) * eps
    vp_err = np.abs(r - r0).max() / np.abs(r0).max()
    assert vp_err > 1e-2
    np.testing.assert_allclose(r, r0 / np.sqrt(abar[ts[-1]]), rtol=1e-9)
