"""LiDiff-family import: the sampler against diffusers, the nearest partial-encoder voxel, the
safe checkpoint reader and its key table, BatchNorm folding; slow: an imported folder through
the CLI, its torch-free completion of a real scan, refused options, int8 (the MinkowskiEngine
and ONNX parity is in test_lidiff_minkowski.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lidiff_helpers import HPARAMS, fabricate

from diffssc.models.lidiff import ME_TO_OURS, LidiffDenoiser, fold_batchnorm
from diffssc_export.lidiff_checkpoint import read_checkpoint
from diffssc_export.lidiff_export import load_nets
from diffssc_runtime.errors import InputError
from diffssc_runtime.lidiff.inputs import denoiser_inputs, encoder_inputs, lidiff_coords, lidiff_levels, match_rows
from diffssc_runtime.lidiff.sampler import VPDPMSolver, VPSolverConfig
from diffssc_runtime.sparse.denoiser_inputs import TIE_BREAK
from diffssc_runtime.sparse.keys import OFFSETS_2, OFFSETS_3

# -- the sampler --------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["sde-dpmsolver++", "dpmsolver++"])
@pytest.mark.parametrize("steps", [50, 8, 2, 1])
def test_solver_equals_diffusers_dpmsolver_multistep(algorithm: str, steps: int) -> None:
    """Whole loops with the same eps function and noise: LiDiff's scheduler settings."""
    diffusers = pytest.importorskip("diffusers")
    ref = diffusers.DPMSolverMultistepScheduler(num_train_timesteps=1000, beta_start=3.5e-5, beta_end=0.007,
                                                beta_schedule="linear", algorithm_type=algorithm, solver_order=2)
    ref.set_timesteps(steps)
    ours = VPDPMSolver(VPSolverConfig(steps=steps, algorithm=algorithm))
    assert ref.timesteps.numpy().tolist() == ours.timesteps.tolist()
    rng = np.random.default_rng(steps)
    x = rng.standard_normal((2000, 3))
    xr = torch.tensor(x, dtype=torch.float32)
    for i, t in enumerate(ours.timesteps):
        z = rng.standard_normal(x.shape)
        eps_fn = lambda a: np.tanh(0.7 * a) + 0.05 * i  # noqa: E731
        xr = ref.step(torch.tensor(eps_fn(xr.numpy()), dtype=torch.float32), int(t), xr,
                      variance_noise=torch.tensor(z, dtype=torch.float32)).prev_sample
        x = ours.step(eps_fn(x), x, z if ours.needs_noise() else None)
    np.testing.assert_allclose(x, xr.numpy(), atol=2e-5 * np.abs(x).max())


def test_solver_refuses_missing_noise_and_extra_steps() -> None:
    s = VPDPMSolver(VPSolverConfig(steps=2))
    with pytest.raises(InputError, match="needs noise"):
        s.step(np.zeros(3), np.zeros(3))
    s.step(np.zeros(3), np.zeros(3), np.zeros(3))
    s.step(np.zeros(3), np.zeros(3))  # the final step draws none
    with pytest.raises(InputError, match="all 2 solver steps"):
        s.step(np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="steps must be"):
        VPSolverConfig(steps=1001)


# -- inputs -------------------------------------------------------------------------------------


def test_coordinates_round_half_to_even_in_float32() -> None:
    p = np.array([[0.025, -0.025, 0.075], [0.1249, 1.0, -3.3]], dtype=np.float32)
    expect = torch.round(torch.tensor(p) / 0.05).numpy()
    np.testing.assert_array_equal(lidiff_coords(p, 0.05), expect)


@pytest.mark.slow
def test_match_rows_are_the_tie_broken_nearest_encoder_voxel() -> None:
    rng = np.random.default_rng(0)
    part = rng.uniform(-6, 6, (3000, 3)).astype(np.float32)
    x = rng.uniform(-7, 7, (5000, 3)).astype(np.float32)
    enc = encoder_inputs(part, 0.05)
    lv = lidiff_levels(x, 0.05)
    rows = match_rows(lv, enc)
    targets = enc.pyramid.coords[-1].astype(np.float64) * 16
    for coords, s in zip(lv.coords, (1, 2, 4, 8, 16)):
        q = coords.astype(np.float64) * s + TIE_BREAK
        d = ((q[:, None, :] - targets[None]) ** 2).sum(-1)  # brute force
        np.testing.assert_array_equal(rows[f"match_s{s}"], d.argmin(1))
    # ties exist on the lattice, and the answer does not depend on the order of the points
    exact = ((lv.coords[0][:, None, :] - targets[None] / 1) ** 2).sum(-1)
    assert (np.sort(exact, axis=1)[:, 0] == np.sort(exact, axis=1)[:, 1]).any()
    again = match_rows(lidiff_levels(x[rng.permutation(len(x))], 0.05), encoder_inputs(part[::-1], 0.05))
    perm_targets = encoder_inputs(part[::-1], 0.05).pyramid.coords[-1]
    np.testing.assert_array_equal(perm_targets[again["match_s1"]], enc.pyramid.coords[-1][rows["match_s1"]])


def test_guidance_copies_point_into_their_own_encoder_rows() -> None:
    rng = np.random.default_rng(1)
    part = rng.uniform(-5, 5, (2000, 3)).astype(np.float32)
    x = rng.uniform(-5, 5, (3000, 3)).astype(np.float32)
    cond, null = encoder_inputs(part, 0.05), encoder_inputs(np.zeros((10, 3), np.float32), 0.05)
    assert null.num_rows == 1
    feed = denoiser_inputs(x, [cond, null], 0.05)
    m = lidiff_levels(x, 0.05).voxels.num_voxels
    assert feed["match_s1"].shape == (2 * m,)
    assert feed["match_s1"][:m].max() < cond.num_rows
    assert (feed["match_s1"][m:] == cond.num_rows).all()


# -- checkpoints --------------------------------------------------------------------------------


def test_kernel_order_maps_minkowski_offsets_to_ours() -> None:
    for k, ours in enumerate(ME_TO_OURS[27]):  # ME: first axis fastest, offsets -1..1
        assert OFFSETS_3[ours].tolist() == [k % 3 - 1, (k // 3) % 3 - 1, k // 9 - 1]
    for k, ours in enumerate(ME_TO_OURS[8]):
        assert OFFSETS_2[ours].tolist() == [k % 2, (k // 2) % 2, k // 4]


@pytest.mark.slow
def test_import_loads_every_weight(tmp_path: Path) -> None:
    src = fabricate(tmp_path)
    nets = load_nets(tmp_path / "diff_net.ckpt", tmp_path / "refine_net.ckpt")
    for name, net in nets.graphs().items():
        for key, value in src[name].state_dict().items():
            torch.testing.assert_close(net.state_dict()[key], value, rtol=0, atol=0)
    s = nets.settings
    assert (s["layout"], s["guidance"], s["solver"]["steps"], s["up_factor"]) == ("lidiff", 6.0, 50, 6)


def test_scorelidar_layout_takes_the_generator_and_skips_the_other_nets(tmp_path: Path) -> None:
    fabricate(tmp_path, prefix="generator.")
    ckpt = torch.load(tmp_path / "diff_net.ckpt", weights_only=True)
    ckpt["state_dict"]["teacher.stem.0.kernel"] = torch.zeros(27, 3, 8)
    torch.save(ckpt, tmp_path / "diff_net.ckpt")
    nets = load_nets(tmp_path / "diff_net.ckpt")
    assert nets.settings["layout"] == "scorelidar" and nets.settings["skipped_nets"] == {"teacher": 1}
    assert (nets.settings["solver"]["steps"], nets.settings["guidance"]) == (8, 2.0)


def _edit(tmp_path: Path, edit) -> Path:  # noqa: ANN001
    fabricate(tmp_path)
    ckpt = torch.load(tmp_path / "diff_net.ckpt", weights_only=True)
    edit(ckpt["state_dict"])
    torch.save(ckpt, tmp_path / "bad.ckpt")
    return tmp_path / "bad.ckpt"


def test_missing_key_is_refused_by_name(tmp_path: Path) -> None:
    bad = _edit(tmp_path, lambda s: s.pop("model.up2.1.0.downsample.1.bn.running_var"))
    with pytest.raises(InputError, match=r"1 missing key.*model\.up2\.1\.0\.downsample\.1\.bn\.running_var"):
        load_nets(bad)


def test_unknown_key_is_refused_by_name(tmp_path: Path) -> None:
    bad = _edit(tmp_path, lambda s: s.__setitem__("model.extra_head.weight", torch.zeros(3)))
    with pytest.raises(InputError, match=r"unknown key.*model\.extra_head\.weight"):
        load_nets(bad)
    bad = _edit(tmp_path, lambda s: s.__setitem__("ema.stem.0.kernel", torch.zeros(3)))
    with pytest.raises(InputError, match=r"unknown key.*ema\.stem\.0\.kernel"):
        load_nets(bad)


def test_misshaped_key_is_refused_by_name(tmp_path: Path) -> None:
    bad = _edit(tmp_path, lambda s: s.__setitem__("model.last.2.weight", torch.zeros(4, 20)))
    with pytest.raises(InputError, match=r"mis-shaped.*model\.last\.2\.weight \(4, 20\) != \(3, 20\)"):
        load_nets(bad)


@pytest.mark.slow
def test_lightning_attribute_dict_reads_as_a_plain_dict(tmp_path: Path) -> None:
    """Lightning pickles hyper_parameters as its AttributeDict: read as data, no class needed."""
    pkg = tmp_path / "fake" / "pytorch_lightning" / "utilities"
    pkg.mkdir(parents=True)
    for d in (pkg.parent, pkg):
        (d / "__init__.py").write_text("")
    (pkg / "parsing.py").write_text("class AttributeDict(dict):\n    pass\n")
    fabricate(tmp_path)
    code = (f"import sys, torch; sys.path.insert(0, {str(tmp_path / 'fake')!r});"
            "from pytorch_lightning.utilities.parsing import AttributeDict as A;"
            f"c = torch.load({str(tmp_path / 'diff_net.ckpt')!r}, weights_only=True);"
            "c['hyper_parameters'] = A(c['hyper_parameters']);"
            f"torch.save(c, {str(tmp_path / 'lightning.ckpt')!r})")
    subprocess.run([sys.executable, "-c", code], check=True)
    ckpt = read_checkpoint(tmp_path / "lightning.ckpt")
    assert type(ckpt.hparams) is dict and ckpt.hparams["train"]["uncond_w"] == HPARAMS["train"]["uncond_w"]


class _Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (Path.touch, (self.marker,))


def test_checkpoint_whose_pickle_runs_code_is_refused_and_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / "was_executed"
    torch.save({"state_dict": {}, "hyper_parameters": _Exploit(marker)}, tmp_path / "evil.ckpt")
    with pytest.raises(InputError, match=r"evil\.ckpt: refused.*never runs pickled code"):
        read_checkpoint(tmp_path / "evil.ckpt")
    assert not marker.exists()


def test_not_a_checkpoint_names_the_file(tmp_path: Path) -> None:
    (tmp_path / "x.ckpt").write_bytes(b"not a zip")
    with pytest.raises(InputError, match=r"x\.ckpt: not a readable torch checkpoint"):
        read_checkpoint(tmp_path / "x.ckpt")
    torch.save({"weights": {}}, tmp_path / "y.ckpt")
    with pytest.raises(InputError, match=r"y\.ckpt: no 'state_dict'"):
        read_checkpoint(tmp_path / "y.ckpt")


def test_batchnorm_folds_into_the_convs() -> None:
    from lidiff_helpers import randomize_batchnorm

    from diffssc.models.denoiser import maps_to_torch

    torch.manual_seed(0)
    net = randomize_batchnorm(LidiffDenoiser(3, 24), 3)
    rng = np.random.default_rng(0)
    part = rng.uniform(-4, 4, (800, 3)).astype(np.float32)
    x = (part + rng.normal(0, 0.2, part.shape)).astype(np.float32)
    enc = encoder_inputs(part, 0.05)
    feed = maps_to_torch(denoiser_inputs(x, [enc], 0.05))
    feats = torch.randn(enc.num_rows, 64)
    import copy

    with torch.no_grad():
        ref = net(torch.from_numpy(x), torch.tensor([400]), feats, feed)
        folded = fold_batchnorm(copy.deepcopy(net))
        out = folded(torch.from_numpy(x), torch.tensor([400]), feats, feed)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    torch.testing.assert_close(out, ref, atol=1e-5 * float(ref.abs().max()), rtol=0)


# -- the imported folder, torch-free completion ---------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "diffssc-synth-cpu"


@pytest.fixture(scope="module")
def small_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small-width fabricated LiDiff import (out_dim 24, refiner cr 0.25) through the CLI."""
    from diffssc.cli import main

    base = tmp_path_factory.mktemp("lidiff_small")
    fabricate(base)
    rc = main(["import", "lidiff", "--diffusion", str(base / "diff_net.ckpt"), "--refine", str(base / "refine_net.ckpt"),
               "--out", str(base / "model"), "--segmenter", str(SHIPPED), "--plan-parts", "1"])
    assert rc == 0
    return base / "model"


def test_import_cli_refuses_a_bad_key_and_leaves_no_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from diffssc.cli import main

    bad = _edit(tmp_path, lambda s: s.pop("partial_enc.stage3.0.net.1.bn.weight"))
    rc = main(["import", "lidiff", "--diffusion", str(bad), "--out", str(tmp_path / "m"), "--segmenter", "none"])
    assert rc == 2
    assert "partial_enc.stage3.0.net.1.bn.weight" in capsys.readouterr().err
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.*"))


@pytest.mark.slow  # the small_model fixture exports three graphs (40 s)
def test_imported_folder_records_settings_and_sources(small_model: Path) -> None:
    import json

    m = json.loads((small_model / "manifest.json").read_text())
    assert m["format"] == "diffssc-lidiff" and set(m["graphs"]) == {"encoder", "denoiser", "refiner"}
    assert m["solver"]["steps"] == 50 and m["solver"]["algorithm"] == "sde-dpmsolver++" and m["guidance"] == 6.0
    assert m["segmenter"]["source"] == SHIPPED.name and (small_model / "segmenter" / "segmenter.onnx").is_file()
    assert len(m["sources"]["diffusion"]["sha256"]) == 64
    from diffssc.cli import main

    assert main(["info", str(small_model)]) == 0


@pytest.mark.slow  # the small_model fixture exports three graphs (40 s)
def test_complete_runs_torch_free_on_a_real_scan(small_model: Path, kitti_full: Path, tmp_path: Path) -> None:
    scan = kitti_full / "sequences" / "00" / "velodyne" / "000000.bin"
    script = (
        "import sys; sys.modules['torch'] = None\n"
        "from diffssc.cli import main\n"
        f"sys.exit(main(['complete', {str(scan)!r}, '--model', {str(small_model)!r}, '--out', {str(tmp_path)!r},"
        " '--points', '4000', '--steps', '2', '--no-png']))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    res = np.load(tmp_path / "sequences" / "00" / "predictions" / "000000.npz")
    assert res["points"].shape[1] == 3 and res["points"].shape[0] % 6 == 0  # 6 refined points per point
    assert 0 < res["points"].shape[0] <= 6 * 4000  # LiDiff's crop keeps a part of the 4000 sampled points
    assert len(np.unique(res["labels"])) > 3  # classes of the copied segmenter, by nearest input point
    assert "dpmsolver++ sde-dpmsolver++" in str(res["settings"])


@pytest.mark.slow
@pytest.mark.parametrize("flags,match", [
    (["--sampler", "ddim"], "samples with its DPM-Solver"),
    (["--stages", "no-diffusion"], "refines the diffusion output only"),
    (["--no-carve"], "--no-carve has no effect"),
])
def test_options_an_imported_model_does_not_have_are_refused(small_model: Path, tmp_path: Path, flags: list,
                                                             match: str, capsys: pytest.CaptureFixture) -> None:
    from diffssc.cli import main

    scan = tmp_path / "s.bin"
    np.random.default_rng(0).uniform(-20, 20, (5000, 4)).astype(np.float32).tofile(scan)
    assert main(["complete", str(scan), "--model", str(small_model), "--out", str(tmp_path / "o"), *flags]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "o" / "sequences").exists()


@pytest.mark.slow  # the small_model fixture exports three graphs (40 s)
def test_int8_variant_of_an_imported_model(small_model: Path, tmp_path: Path) -> None:
    import shutil

    from diffssc_export.precision import write_variants
    from diffssc_runtime.lidiff.pipeline import LidiffPipeline

    model = tmp_path / "model"
    shutil.copytree(small_model, model)
    write_variants(model, ["int8"])
    fp32, int8 = LidiffPipeline.from_dir(model), LidiffPipeline.from_dir(model, precision="int8")
    assert int8.sessions["denoiser"].path.name == "denoiser.int8.onnx"
    part = np.random.default_rng(0).uniform(-8, 8, (3000, 3)).astype(np.float32)
    a, b = fp32.encode(part)[1], int8.encode(part)[1]
    rel = np.sqrt(((a - b) ** 2).mean() / (a ** 2).mean())
    assert 0 < rel < 0.05, rel


def test_farthest_point_sampling_equals_the_naive_algorithm() -> None:
    from diffssc_runtime.lidiff.pipeline import farthest_point_sample

    pts = np.random.default_rng(3).uniform(-10, 10, (700, 3))
    dist, rows, row = np.full(700, np.inf), [], 0
    for _ in range(90):  # the textbook loop: from row 0, always the point farthest from the chosen ones
        rows.append(row)
        dist = np.minimum(dist, ((pts - pts[row]) ** 2).sum(1))
        row = int(np.argmax(dist))
    np.testing.assert_array_equal(farthest_point_sample(pts, 90), rows)
    np.testing.assert_array_equal(farthest_point_sample(pts[:50], 90), np.arange(50))
