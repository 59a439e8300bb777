"""Step distillation (docs/sampler_derivation.md, Sec. 7): the student's grid, Eq. (D1)'s target,
the zero-loss and one-step-oracle properties on an exact Gaussian teacher, and the torch task."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffssc_runtime.errors import InputError
from diffssc_runtime.sampling.distillation import (
    channel_weights,
    eps_target,
    step_weights,
    student_grid,
    student_step,
    student_targets,
    teacher_states,
)
from diffssc_runtime.sampling.loop import initial_sample, sample_loop
from diffssc_runtime.sampling.samplers import make_sampler
from diffssc_runtime.sampling.schedules import NoiseSchedule, ScheduleConfig

SCHEDULE = NoiseSchedule(ScheduleConfig(name="cosine", truncation=50))
MU, S2 = 0.3, 0.05  # Gaussian data x_0 ~ N(MU, S2): E[eps | x_t] is exact


def gaussian_eps(x: np.ndarray, t: int) -> np.ndarray:
    """The exact ``E[eps | x_t]`` for ``x_0 ~ N(MU, S2)``: a teacher with no model error."""
    sig = SCHEDULE.sigma(t)
    return sig * (x - MU) / (S2 + sig**2)


def teacher(steps: int = 20, name: str = "ddim"):  # noqa: ANN201
    return make_sampler(SCHEDULE, {"name": name, "steps": steps})


@pytest.mark.parametrize("s", [1, 2, 4, 5, 10])
def test_student_grid_is_the_student_samplers_own(s: int) -> None:
    t = teacher(20)
    grid = student_grid(t, s)
    own = make_sampler(SCHEDULE, {"name": "ddim", "steps": s})
    assert np.array_equal(grid.timesteps, own.timesteps)
    assert np.allclose(grid.sigmas, own.step_sigmas)
    assert grid.teacher_index[-1] == 20 and np.all(np.diff(grid.teacher_index) == 20 // s)


def test_student_grid_refuses_steps_that_do_not_nest() -> None:
    with pytest.raises(InputError, match="must divide"):
        student_grid(teacher(20), 3)
    with pytest.raises(InputError, match="deterministic"):
        teacher_states(gaussian_eps, np.zeros(3), make_sampler(SCHEDULE, {"name": "ddim", "steps": 4, "eta": 1.0}),
                       student_grid(teacher(4), 2))


def test_eps_target_inverts_the_student_step() -> None:
    rng = np.random.default_rng(0)
    x_t, x_s = rng.standard_normal((2, 50, 23))
    for sig_t, sig_s in ((0.5, 0.4), (0.28, 0.0)):
        eps = eps_target(x_t, x_s, sig_t, sig_s)
        assert np.allclose(student_step(eps, x_t, sig_t, sig_s), x_s, atol=1e-12)
    with pytest.raises(InputError):
        eps_target(x_t, x_s, 0.3, 0.3)


def test_step_weights_are_one_or_the_squared_landing_gap() -> None:
    grid = student_grid(teacher(20), 4)
    assert np.array_equal(step_weights(grid, "noise"), np.ones(4))
    w = step_weights(grid, "landing")
    gap = grid.sigmas[:-1] - grid.sigmas[1:]  # sigma_i - sigma_{i+1} > 0
    assert np.isclose(w.mean(), 1.0) and np.allclose(w / w[0], (gap / gap[0]) ** 2)
    # the landing error of a step is (sigma_i - sigma_{i+1}) times its unit-noise error (Eq. D1)
    rng = np.random.default_rng(0)
    x_t, x_s, d = rng.standard_normal((3, 40, 5))
    for i in range(4):
        eps = eps_target(x_t, x_s, grid.sigmas[i], grid.sigmas[i + 1])
        landed = student_step(eps + d, x_t, grid.sigmas[i], grid.sigmas[i + 1])
        assert np.allclose(((landed - x_s) ** 2).mean(), gap[i] ** 2 * (d**2).mean())
    with pytest.raises(InputError, match="step_weight"):
        step_weights(grid, "snr")


def test_channel_weights_balance_points_and_classes() -> None:
    assert np.array_equal(channel_weights(20, "uniform"), np.ones(23))
    w = channel_weights(20, "balanced")
    assert w.shape == (23,) and np.isclose(w.mean(), 1.0)
    assert np.isclose(w[:3].sum(), w[3:].sum()) and np.all(w[:3] == w[0]) and np.all(w[3:] == w[3])
    with pytest.raises(InputError, match="channel_weight"):
        channel_weights(20, "xyz")


@pytest.mark.parametrize("s", [1, 2, 4, 10])
def test_student_equal_to_the_teachers_k_step_map_has_zero_loss(s: int) -> None:
    """The student whose one step IS the teacher's k DDIM steps (run from the student's input)
    predicts exactly Eq. (D1)'s target at every student step: zero distillation loss."""
    t = teacher(20)
    grid = student_grid(t, s)
    k = 20 // s
    z = np.random.default_rng(1).standard_normal(400)
    targets = student_targets(teacher_states(gaussian_eps, initial_sample(t.init_noise_sigma, z), t, grid), grid)

    def k_step_student(x: np.ndarray, i: int) -> np.ndarray:
        j0 = int(grid.teacher_index[i])
        for tt in t.timesteps[j0:j0 + k].tolist():
            x = t.step(gaussian_eps(x, tt), tt, x).prev_sample
        return (x_in - x) / (grid.sigmas[i] - grid.sigmas[i + 1])

    losses = []
    for i, (tt, x_in, target) in enumerate(targets):
        assert tt == grid.timesteps[i]
        losses.append(float(np.mean((k_step_student(x_in, i) - target) ** 2)))
    assert max(losses) < 1e-24
    # ... and a student that is not the k-step map (the teacher itself, one step) has a loss
    if k > 1:
        assert np.mean((gaussian_eps(targets[-1][1], targets[-1][0]) - targets[-1][2]) ** 2) > 1e-8


@pytest.mark.parametrize("name", ["ddim", "dpmsolver++"])
@pytest.mark.parametrize("s", [1, 2, 4])
def test_one_step_oracle_reproduces_the_teachers_chain(name: str, s: int) -> None:
    """The runtime's own S-step DDIM loop, fed Eq. (D1)'s target at each of its steps, ends on the
    teacher's 20-step result (deterministic DDIM or multistep DPM-Solver++ 2M)."""
    t = teacher(20, name)
    grid = student_grid(t, s)
    z = np.random.default_rng(2).standard_normal(300)
    x_T = initial_sample(t.init_noise_sigma, z)
    states = teacher_states(gaussian_eps, x_T, t, grid)
    assert np.array_equal(states[-1], sample_loop(gaussian_eps, x_T, t))  # the kept chain is the chain
    targets = {tt: (x, e) for tt, x, e in student_targets(states, grid)}

    def oracle(x: np.ndarray, tt: int) -> np.ndarray:
        x_kept, e = targets[tt]
        assert np.allclose(x, x_kept, atol=1e-12)  # the student's loop is on the teacher's chain
        return e

    student = make_sampler(SCHEDULE, {"name": "ddim", "steps": s})
    out = sample_loop(oracle, initial_sample(student.init_noise_sigma, z), student)
    assert np.allclose(out, states[-1], atol=1e-12)
    if s < 20:  # while the teacher's own S-step DDIM does not
        assert not np.allclose(sample_loop(gaussian_eps, x_T, make_sampler(SCHEDULE, {"name": "ddim", "steps": s})),
                               states[-1], atol=1e-4)


# -- torch: the task --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def distill_setup(tiny_model: dict[str, Path], tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    from helpers import small_config

    d = small_config("distill", steps=4).to_dict()
    d["sampler"] = {"name": "ddim", "steps": 2}
    d["distill"] = {"teacher": str(tiny_model["checkpoints"] / "diffusion"), "teacher_sampler": {"name": "ddim", "steps": 4}}
    d["training"]["distill"].update({"ckpt_interval": 2, "val_sampler_steps": 2})
    d["guidance"]["weight"] = 1.0
    return d, tiny_model


def _task(d: dict, data: Path):  # noqa: ANN202
    from diffssc.config import Config
    from diffssc.tasks import make_task

    return make_task("distill", Config.from_dict(d), data)


@pytest.mark.slow
def test_distill_batch_holds_the_teachers_chain(distill_setup, tmp_path: Path) -> None:  # noqa: ANN001
    from diffssc.config import Config
    from diffssc.tasks import make_task
    from diffssc.tensors import tensorize

    d, tm = distill_setup
    task = make_task("distill", Config.from_dict(d), tm["data"])
    items = [task.train_set[0], task.train_set[1]]
    b = task.make_batch(items, [np.random.default_rng(0), np.random.default_rng(1)])
    ts = task.teacher.grid.timesteps.tolist()
    assert ts == task.teacher.sampler.timesteps[::2].tolist()  # a 4-step teacher, a 2-step student
    assert len(b["sizes"]) == 4 and b["t"].tolist() == ts + ts  # scene-major
    assert b["sizes"][0] == b["sizes"][1] and b["sizes"][2] == b["sizes"][3]
    # the first student step of each scene starts where a completion starts: anchor + sigma_max W z
    from diffssc.distill import distill_example

    ex = distill_example(items[0], np.random.default_rng(0), task.config)
    n = ex["anchor"].shape[0]
    w = task.teacher.w_diag.numpy()
    assert np.allclose(b["y_t"][:n], ex["anchor"] + w * task.teacher.sampler.init_noise_sigma * ex["z"], atol=1e-5)
    # the teacher itself as the student: its loss is what the k-step chain adds (not zero) ...
    model = task.build_model(task.config)
    model.load_state_dict(task.initial_weights())
    bt = tensorize(b, "cpu")
    with torch.no_grad():
        loss, terms = task.criterion(task.forward(model, bt), bt)
    assert 0.0 < float(loss) < 1.0 and "distill_mse" in terms
    # ... and a student that outputs the targets has none
    loss0, _ = task.criterion(bt["eps"].clone(), bt)
    assert float(loss0) == 0.0
    # an error of 1 in the point channels of the last student step only: each weighting counts it as it says
    assert np.array_equal(b["step_weight"], np.ones(4, np.float32))
    off = bt["eps"].clone()
    last = np.repeat(np.array([0, 1, 0, 1]), b["sizes"]).astype(bool)  # [N] rows of each scene's last step
    off[torch.from_numpy(last), :3] += 1.0
    c = 3 + task.config.num_classes
    loss1, _ = task.criterion(off, bt)
    assert np.isclose(float(loss1), 0.5 * 3 / c, rtol=1e-5)  # two of four scans, 3 of 3 + C channels
    for step_weight, channel_weight in (("landing", "uniform"), ("noise", "balanced"), ("landing", "balanced")):
        dw = json.loads(json.dumps(d))
        dw["distill"].update(step_weight=step_weight, channel_weight=channel_weight)
        tw = make_task("distill", Config.from_dict(dw), tm["data"])
        bw = tensorize(tw.make_batch(items, [np.random.default_rng(0), np.random.default_rng(1)]), "cpu")
        sw = step_weights(tw.teacher.grid, step_weight)  # [2]
        cw = channel_weights(task.config.num_classes, channel_weight)
        offw = bw["eps"].clone()
        offw[torch.from_numpy(last), :3] += 1.0
        lw, _ = tw.criterion(offw, bw)
        assert np.isclose(float(lw), sw[1] * 2 / 4 * cw[:3].sum() / c, rtol=1e-5), (step_weight, channel_weight)


@pytest.mark.slow
def test_distill_trains_resumes_and_records_what_it_was_distilled_for(distill_setup, tmp_path: Path) -> None:  # noqa: ANN001
    from diffssc.checkpoint import latest_checkpoint, load_checkpoint
    from diffssc.config import Config
    from diffssc.train import TrainOptions, train

    d, tm = distill_setup
    cfg = Config.from_dict(d)
    full, part = tmp_path / "full", tmp_path / "part"
    train("distill", cfg, tm["data"], full, TrainOptions(progress=False))
    train("distill", cfg, tm["data"], part, TrainOptions(max_steps=2, progress=False))
    train("distill", cfg, tm["data"], part, TrainOptions(resume=True, progress=False))
    a, b = (load_checkpoint(latest_checkpoint(p)) for p in (full, part))
    assert a.net == "diffusion" and a.step == 4  # a student is a diffusion checkpoint
    for k in a.weights:
        assert torch.equal(a.weights[k], b.weights[k]), k
    assert a.state["extra"]["student"]["steps"] == 2
    teacher = load_checkpoint(tm["checkpoints"] / "diffusion" / "checkpoints" / json.loads(
        (tm["checkpoints"] / "diffusion" / "checkpoints" / "latest.json").read_text())["dir"], with_state=False)
    assert any(not torch.equal(a.weights[k], teacher.weights[k]) for k in a.weights)  # it trained
    recs = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    assert all("distill_mse" in r for r in recs if "lr" in r)


@pytest.mark.slow
def test_distill_refuses_a_guided_student_and_a_stochastic_teacher(distill_setup) -> None:  # noqa: ANN001
    d, tm = distill_setup
    bad = json.loads(json.dumps(d))
    bad["guidance"]["weight"] = 3.0
    with pytest.raises(InputError, match="folded"):
        _task(bad, tm["data"])
    bad = json.loads(json.dumps(d))
    bad["sampler"]["steps"] = 3
    with pytest.raises(InputError, match="must divide"):
        _task(bad, tm["data"])
    bad = json.loads(json.dumps(d))
    bad["distill"]["teacher"] = ""
    with pytest.raises(InputError, match="distill.teacher is not set"):
        _task(bad, tm["data"])
    for key in ("step_weight", "channel_weight"):
        bad = json.loads(json.dumps(d))
        bad["distill"][key] = "snr"
        with pytest.raises(InputError, match=f"distill.{key} must be one of"):
            _task(bad, tm["data"])


@pytest.mark.slow
def test_distill_all_scans_trains_on_the_frames_without_ground_truth(distill_setup) -> None:  # noqa: ANN001
    d, tm = distill_setup
    gt_only = _task(d, tm["data"])
    every = json.loads(json.dumps(d))
    every["distill"]["all_scans"] = True
    task = _task(every, tm["data"])
    assert {f.frame for f in gt_only.train_set.frames} == {"000000", "000005"}  # the GT frames of helpers.synth_root
    assert len(task.train_set) == 3 * len(gt_only.train_set)  # all six frames of each training sequence
    assert [f.frame for f in task.val_set.frames] == [f.frame for f in gt_only.val_set.frames]  # validation scores against GT
    b = task.make_batch([task.train_set[1]], [np.random.default_rng(0)])  # frame 000001 has no gt_points
    assert len(b["sizes"]) == 2 and np.isfinite(b["eps"]).all()


# -- export and deploy: a student folder beside its teacher -------------------------------------


@pytest.fixture(scope="module")
def student_model(distill_setup, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: ANN001
    from diffssc.config import Config
    from diffssc.train import TrainOptions, train
    from diffssc_export.onnx_export import export_model

    d, tm = distill_setup
    base = tmp_path_factory.mktemp("student")
    train("distill", Config.from_dict(d), tm["data"], base / "ckpt" / "diffusion", TrainOptions(progress=False))
    export_model(base / "ckpt", tm["model"] / "students" / "s2", base=tm["model"])
    return tm["model"] / "students" / "s2"


@pytest.mark.slow
def test_student_folder_holds_its_own_graphs_and_runs_beside_the_teacher(student_model: Path) -> None:
    import warnings

    from helpers import small_scan

    from diffssc_runtime.model.manifest import read_manifest
    from diffssc_runtime.pipeline import CompletionOptions, Pipeline

    m = read_manifest(student_model)
    assert sorted(m["files"]) == ["condition.onnx", "denoiser.onnx"]  # the segmenter and refiner are the base's
    assert m["base"] == "../.." and m["base_graphs"] == ["segmenter", "refiner"]
    assert m["distilled"]["steps"] == 2 and m["sampler"]["steps"] == 2 and m["distilled"]["guidance_folded"] is False
    assert not (student_model / "segmenter.onnx").exists() and (student_model / "checkpoints" / "diffusion").is_dir()
    pipe = Pipeline.from_dir(student_model, threads=1)
    assert pipe.sessions["segmenter"].path.parent == student_model.parent.parent
    scan = small_scan()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its own setting (the manifest's default): no warning
        done = pipe.complete(scan, CompletionOptions(num_points=200, repeats=2))
    assert done.settings["steps"] == 2 and done.settings["sampler"] == "ddim"
    with pytest.warns(UserWarning, match="distilled for ddim 2 steps"):
        pipe.complete(scan, CompletionOptions(num_points=200, repeats=2, steps=5))


@pytest.mark.slow
def test_student_verifies_against_its_torch_reference(student_model: Path) -> None:
    from helpers import small_scan

    from diffssc_export.verify import verify_model

    report = verify_model(student_model, student_model / "checkpoints", scan=small_scan())
    assert {r["steps"] for r in report.loops} == {2} and report.graphs


@pytest.mark.slow
def test_student_of_another_base_export_is_refused(student_model: Path, tmp_path: Path) -> None:
    import shutil

    from diffssc_runtime.errors import ModelError
    from diffssc_runtime.pipeline import Pipeline

    copy = tmp_path / "model"
    shutil.copytree(student_model.parent.parent, copy)
    mpath = copy / "manifest.json"
    m = json.loads(mpath.read_text())
    m["weights_sha256"] = "0" * 64
    mpath.write_text(json.dumps(m))
    with pytest.raises(ModelError, match="exported beside another export"):
        Pipeline.from_dir(copy / "students" / "s2")


@pytest.mark.slow
def test_shipped_student_runs_beside_the_shipped_teacher() -> None:
    import warnings

    from helpers import small_scan

    from diffssc_runtime.model.manifest import read_manifest
    from diffssc_runtime.pipeline import CompletionOptions, Pipeline

    repo = Path(__file__).resolve().parents[1]
    student, teacher = repo / "models/diffssc-synth-cpu/students/s2", repo / "models/diffssc-synth-cpu"
    m = read_manifest(student)
    assert m["distilled"]["steps"] == 2 and m["distilled"]["timesteps"] == [49, 24]
    assert m["distilled"]["teacher_sampler"]["steps"] == 20  # round 3: refined on the teacher's own DDIM 20 chain
    assert m["base_weights_sha256"] == read_manifest(teacher)["weights_sha256"]
    pipe = Pipeline.from_dir(student, threads=1)
    assert pipe.support_gate is not None  # its own gate, fitted for its weights (read_gate checks the hash)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        done = pipe.complete(small_scan(), CompletionOptions(num_points=500, repeats=2))
    assert done.settings["steps"] == 2 and done.points.shape[0] > 0


@pytest.mark.slow
def test_student_precision_variant_is_refused_with_the_reason(student_model: Path) -> None:
    from diffssc_runtime.errors import ModelError
    from diffssc_runtime.pipeline import Pipeline

    with pytest.raises(ModelError, match="fp32 graphs only"):
        Pipeline.from_dir(student_model, precision="int8")
