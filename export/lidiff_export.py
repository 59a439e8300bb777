"""``diffssc import lidiff``: LiDiff / ScoreLiDAR checkpoints -> ONNX graphs + manifest +
safetensors, run torch-free by ``diffssc_runtime.lidiff``.

Three graphs (BatchNorm folded into the convs, ``diffssc.models.lidiff.fold_batchnorm``):

- ``encoder``: ``points [N_c, 3]`` + its pyramid -> ``part_feats [M_16, cs4]``;
- ``denoiser``: ``x_t [N, 3]``, ``t [1]``, ``part_feats [R, cs4]`` + pyramid + ``match_s{s}``
  -> ``eps [N, 3]`` (classifier-free guidance: two tiled copies in one call);
- ``refiner`` (with ``--refine``): ``points [N, 3]`` + pyramid -> ``offsets [N, 3 k]``.

The schedule, solver steps and guidance weight come from the checkpoint's hyper-parameters
(``diff.*``, ``train.uncond_w``), with ``--steps`` / ``--guidance`` overriding them.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from diffssc.models.lidiff import (BASE_WIDTHS, LidiffDenoiser, LidiffEncoder, LidiffRefiner, fold_batchnorm,
                                  lidiff_widths)
from diffssc_runtime.config_base import is_integer
from diffssc_runtime.errors import InputError
from diffssc_runtime.io.files import atomic_write_bytes
from diffssc_runtime.lidiff.inputs import LEVELS, denoiser_inputs, encoder_inputs, lidiff_levels, match_names
from diffssc_runtime.lidiff.manifest import FORMAT, FORMAT_VERSION, GRAPH_LEADING
from diffssc_runtime.lidiff.sampler import VPSolverConfig
from diffssc_runtime.model.folder import LIDIFF
from diffssc_runtime.sparse.keys import MAX_ABS_COORD
from diffssc_runtime.sparse.pyramid import pyramid_names, pyramid_plans

from .lidiff_checkpoint import (LAYOUTS, REFINE_PREFIX, LidiffCheckpoint, check_prefixes, checked_state,
                                detect_layout, read_checkpoint)
from .lidiff_hparams import HPARAMS, RESAVE, hparam, sentence
from .model_folder import ModelFolderWriter
from .onnx_export import export_onnx
from .specs import GraphSpec, pyramid_axes, random_cloud

__all__ = ["ImportOptions", "ImportedNets", "graph_spec", "import_lidiff", "import_main", "load_nets", "random_import"]

#: Published defaults where a checkpoint's hyper-parameters are silent (LiDiff's config.yaml and
#: its completion pipeline; ScoreLiDAR's pipeline: 8 steps, guidance 2).
DEFAULTS = {"resolution": 0.05, "num_points": 180000, "max_range": 50.0, "min_range": 3.5, "out_dim": 96,
            "t_steps": 1000, "beta_start": 3.5e-5, "beta_end": 0.007}
LAYOUT_SAMPLING = {"lidiff": {"steps": 50, "guidance": 6.0}, "scorelidar": {"steps": 8, "guidance": 2.0}}
RESOLUTION = 0.05
#: Parts of every conv plan of the LiDiff graphs (``geometry.conv_plan``; fixed at export), the
#: default of ``--plan-parts``: one part's gathered pairs are alive at a time. With 1 part,
#: ScoreLiDAR's setting (180k points, two guidance copies) passed 20 GB of memory on the
#: benchmark scan, with 8 it peaks at 7 GB; a graph then holds 8x the nodes (about 100k for the
#: denoiser, 25 s to load a session) (docs/benchmarks.md).
PLAN_PARTS = 8


def encoder_input_names() -> list[str]:
    """The encoder's inputs: the pyramid without the transposed convs' plans (it has no decoder)."""
    return [n for n in pyramid_names(LEVELS) if not n.startswith("up_")]


def graph_spec(name: str, part_channels: int = 256, parts: int = PLAN_PARTS) -> GraphSpec:
    """The export spec of one LiDiff graph (names, symbolic axes, dummy inputs at 0.05 m;
    ``part_channels``: the encoder's output width, ``cs4``; ``parts``: of every conv plan)."""
    axes_all = pyramid_axes(LEVELS)
    if name in ("encoder", "refiner"):
        names = encoder_input_names() if name == "encoder" else pyramid_names(LEVELS)
        axes = {"points": {0: "num_points"}, **{n: axes_all[n] for n in names}}

        def dummy(seed: int, n: int = 3000) -> dict[str, np.ndarray]:
            pts = random_cloud(seed, n).astype(np.float32)
            tensors = pyramid_plans(lidiff_levels(pts, RESOLUTION), 1, parts).tensors
            return {"points": pts, **{k: tensors[k] for k in names}}

        return GraphSpec(name, list(axes), ["part_feats" if name == "encoder" else "offsets"], axes, dummy=dummy)
    if name != "denoiser":
        raise InputError(f"unknown LiDiff graph {name!r}")
    axes = {"x_t": {0: "num_points"}, "t": {}, "part_feats": {0: "num_part_rows"}, **axes_all,
            **{m: {0: f"num_voxels_s{m.split('_s')[1]}"} for m in match_names()}}

    def dummy_den(seed: int, n: int = 3000) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        part = random_cloud(seed, n // 3).astype(np.float32)
        x = (np.repeat(part, 3, axis=0) + rng.normal(0, 0.3, (3 * (n // 3), 3))).astype(np.float32)
        cond = encoder_inputs(part, RESOLUTION, parts)
        null = encoder_inputs(np.zeros((4, 3), np.float32), RESOLUTION, parts)
        feats = rng.normal(size=(cond.num_rows + null.num_rows, part_channels)).astype(np.float32)
        return {"x_t": np.concatenate([x, x]), "t": np.array([500], np.int64), "part_feats": feats,
                **denoiser_inputs(x, [cond, null], RESOLUTION, parts)}

    return GraphSpec("denoiser", list(axes), ["eps"], axes, dummy=dummy_den)


class ImportedNets:
    """The torch nets of one import (eval mode, unfolded) and what configures them."""

    def __init__(self, encoder: LidiffEncoder, denoiser: LidiffDenoiser, refiner: LidiffRefiner | None,
                 settings: dict[str, Any]) -> None:
        self.encoder, self.denoiser, self.refiner, self.settings = encoder, denoiser, refiner, settings

    def graphs(self) -> dict[str, nn.Module]:
        out: dict[str, nn.Module] = {"encoder": self.encoder, "denoiser": self.denoiser}
        if self.refiner is not None:
            out["refiner"] = self.refiner
        return out


def _steps(hp: dict, layout: str, steps: int | None, t_steps: int, path: Path) -> int:
    """Solver steps S: ``--steps``, else the checkpoint's ``diff.s_steps`` (LiDiff) or the
    layout's default; ``1 <= S <= T`` as ``diffssc complete --steps``."""
    default = LAYOUT_SAMPLING[layout]["steps"]
    if steps is None and layout != "scorelidar":
        steps = hparam(hp, "diff.s_steps", path, default, high=t_steps)
    note = f" (at most T = hyper_parameters.diff.t_steps = {t_steps} of {path})"
    return HPARAMS["diff.s_steps"].within(high=t_steps).check_flag(default if steps is None else steps, "--steps", note)


def _guidance(hp: dict, layout: str, guidance: float | None, path: Path) -> float:
    """Guidance weight w: ``--guidance``, else the checkpoint's ``train.uncond_w`` (LiDiff) or
    the layout's default; finite, ``0 <= w <= MAX_GUIDANCE`` as ``diffssc complete --guidance``."""
    if guidance is not None:
        return float(HPARAMS["train.uncond_w"].check_flag(guidance, "--guidance", " (1 = no guidance)"))
    default = LAYOUT_SAMPLING[layout]["guidance"]
    return float(default if layout == "scorelidar" else hparam(hp, "train.uncond_w", path, default))


def _betas(hp: dict, path: Path) -> tuple[float, float]:
    """The linear schedule's ends, ``0 < beta_start <= beta_end < 1``."""
    start = float(hparam(hp, "diff.beta_start", path, DEFAULTS["beta_start"]))
    end = float(hparam(hp, "diff.beta_end", path, DEFAULTS["beta_end"]))
    if start > end:
        raise InputError(f"{path}: hyper_parameters.diff.beta_start = {start!r} exceeds diff.beta_end = {end!r}; "
                         "the betas rise linearly from beta_start to beta_end. "
                         + sentence(RESAVE.format(what=f"LiDiff's {DEFAULTS['beta_start']} and {DEFAULTS['beta_end']}")))
    return start, end


def _settings(hp: dict, layout: str, steps: int | None, guidance: float | None, path: Path) -> dict[str, Any]:
    """Schedule, solver, guidance and data settings from the hyper-parameters (``diff``,
    ``train``, ``data``), published defaults where absent, overrides applied; every value
    checked against its range (``lidiff_hparams.HPARAMS``) before it is used."""
    t_steps = hparam(hp, "diff.t_steps", path, DEFAULTS["t_steps"])
    beta_start, beta_end = _betas(hp, path)
    solver = VPSolverConfig(num_train_timesteps=t_steps, beta_start=beta_start, beta_end=beta_end,
                            steps=_steps(hp, layout, steps, t_steps, path))
    resolution = hparam(hp, "data.resolution", path, DEFAULTS["resolution"], low=RESOLUTION, high=RESOLUTION)
    return {
        "layout": layout, "solver": solver.to_dict(), "guidance": _guidance(hp, layout, guidance, path),
        "training_beta_func": hparam(hp, "diff.beta_func", path, "linear"),
        "resolution": float(resolution), "num_points": hparam(hp, "data.num_points", path, DEFAULTS["num_points"]),
        "max_range": float(hparam(hp, "data.max_range", path, DEFAULTS["max_range"], low=DEFAULTS["min_range"],
                                  high=MAX_ABS_COORD * RESOLUTION)),  # beyond it no point has a voxel key
        "min_range": DEFAULTS["min_range"],
    }


#: LiDiff's refinement: 6 points per point (``train.up_factor``).
_UP_FACTOR = 6


def _head(ckpt: LidiffCheckpoint, key: str, axis: int) -> int | None:
    """Size ``axis`` of the 2-D tensor ``key`` of the state dict (None: absent or not 2-D; the
    key table then names it)."""
    value = ckpt.state.get(key)
    return int(value.shape[axis]) if value is not None and value.ndim == 2 else None


def _out_dim(ckpt: LidiffCheckpoint, den_prefix: str) -> int:
    """``model.out_dim``, checked against the width of the denoiser's head in the state dict
    (``last.0.weight`` ``[20, cs8]``, ``cs8 = out_dim``); that width where the hyper-parameters
    are silent."""
    key = f"{den_prefix}last.0.weight"
    width = _head(ckpt, key, 1)
    out_dim = hparam(ckpt.hparams, "model.out_dim", ckpt.path)
    if out_dim is None:
        return width or DEFAULTS["out_dim"]
    if width is not None and lidiff_widths(out_dim)[8] != width:
        raise InputError(f"{ckpt.path}: hyper_parameters.model.out_dim = {out_dim} does not match the state dict: {key} "
                         f"is {list(ckpt.state[key].shape)}, the head of out_dim {width}. "
                         + sentence(RESAVE.format(what=f"model.out_dim = {width}, the width of its weights")))
    return out_dim


def _up_factor(rck: LidiffCheckpoint) -> int:
    """The refinement checkpoint's ``train.up_factor`` k, checked against its head in the state
    dict (``last.2.weight`` ``[3 k, 20]``); k of the head where the hyper-parameters are silent."""
    key = f"{REFINE_PREFIX}last.2.weight"
    rows = _head(rck, key, 0)
    up = hparam(rck.hparams, "train.up_factor", rck.path)
    if up is None:
        return rows // 3 if rows and rows % 3 == 0 else _UP_FACTOR
    if rows is not None and rows != 3 * up:
        fix = (sentence(RESAVE.format(what=f"train.up_factor = {rows // 3}")) if rows and rows % 3 == 0 else
               "The refinement net is not of the published architecture (3 offsets per refined point).")
        raise InputError(f"{rck.path}: hyper_parameters.train.up_factor = {up} does not match the state dict: {key} has "
                         f"{rows} rows, 3 offsets per refined point for up_factor {rows / 3:g}. {fix}")
    return up


def _refiner_ratio(rck: LidiffCheckpoint) -> float:
    """MinkUNet's width ratio ``cr``: the stem's output channels over LiDiff's 32 (1 where the
    stem kernel is absent or not 3-D: the key table then names it)."""
    key = f"{REFINE_PREFIX}stem.0.kernel"
    stem = rck.state.get(key)
    if stem is None or stem.ndim != 3:
        return 1.0
    if stem.shape[-1] < 1:
        raise InputError(f"{rck.path}: {key} is {list(stem.shape)}, a net without channels; the refinement net is "
                         "not of the published architecture")
    return float(stem.shape[-1]) / BASE_WIDTHS[0]


def load_nets(diffusion: str | Path, refine: str | Path | None = None, layout: str = "auto",
              steps: int | None = None, guidance: float | None = None) -> ImportedNets:
    """Read the checkpoints and load the nets. Every hyper-parameter (``lidiff_hparams``) and
    every key, shape, dtype and value of the state dicts (``checked_state``, against the nets on
    the meta device) is checked before the first net is built."""
    ckpt = read_checkpoint(diffusion)
    layout = detect_layout(ckpt) if layout == "auto" else layout
    if layout not in LAYOUTS:
        raise InputError(f"unknown layout {layout!r}; choose auto, {', '.join(LAYOUTS)}")
    enc_prefix, den_prefix, refuse = LAYOUTS[layout]
    skipped = check_prefixes(ckpt, (enc_prefix, den_prefix), refuse)
    settings = _settings(ckpt.hparams, layout, steps, guidance, ckpt.path)
    settings["skipped_nets"] = skipped
    out_dim = settings["out_dim"] = _out_dim(ckpt, den_prefix)
    fix = f"The checkpoint is not of the published architecture at model.out_dim = {out_dim}."
    parts: list[tuple[Callable[[], nn.Module], LidiffCheckpoint, str, str, str]] = [
        (lambda: LidiffEncoder(3, out_dim), ckpt, enc_prefix, "partial encoder (MinkGlobalEnc)", fix),
        (lambda: LidiffDenoiser(3, out_dim), ckpt, den_prefix, "denoiser (MinkUNetDiff)", fix)]
    if refine is not None:
        rck = read_checkpoint(refine)
        check_prefixes(rck, (REFINE_PREFIX,), True)
        up, cr = _up_factor(rck), _refiner_ratio(rck)
        settings["up_factor"], settings["refiner_cr"] = up, cr
        parts.append((lambda: LidiffRefiner(3, 3 * up, cr), rck, REFINE_PREFIX, "refinement net (MinkUNet)",
                      f"Its widths follow {REFINE_PREFIX}stem.0.kernel ({cr:g} x LiDiff's) and its head "
                      f"train.up_factor = {up}: the checkpoint is not of the published architecture at that width."))
    states = [checked_state(*part) for part in parts]  # every refusal before any net exists
    nets = []
    for (build, *_), state in zip(parts, states):
        net = build().eval()
        net.load_state_dict(state)
        nets.append(net)
    return ImportedNets(nets[0], nets[1], nets[2] if refine is not None else None, settings)


@dataclass(frozen=True)
class ImportOptions:
    """How ``import_lidiff`` reads and exports (the ``diffssc import lidiff`` flags).

    Attributes:
        layout: ``auto``, ``lidiff`` or ``scorelidar`` (the state-dict prefixes, ``LAYOUTS``).
        steps, guidance: the folder's default solver steps and guidance weight (None: the
            checkpoint's hyper-parameters).
        segmenter: the diffssc model whose segmenter graph is copied to label the input (None:
            the shipped model when found; ``"none"``: no segmenter).
        plan_parts: parts of every conv plan (``PLAN_PARTS``).
    """

    layout: str = "auto"
    steps: int | None = None
    guidance: float | None = None
    segmenter: str | Path | None = None
    plan_parts: int = PLAN_PARTS

    def __post_init__(self) -> None:
        from diffssc_runtime.sparse.plan import MAX_PARTS

        if not is_integer(self.plan_parts) or not 1 <= self.plan_parts <= MAX_PARTS:
            raise InputError(f"--plan-parts must be an integer in [1, {MAX_PARTS}], got {self.plan_parts!r}")


def import_lidiff(diffusion: str | Path, out_dir: str | Path, refine: str | Path | None = None,
                  options: ImportOptions | None = None, overwrite: bool = False) -> Path:
    """Import the checkpoints into the model folder ``out_dir``, built in a temporary folder of
    this writer beside it and renamed into place, the old folder replaced whole with
    ``overwrite`` (``model_folder.ModelFolderWriter``: ``out_dir`` is checked and locked before
    any net is loaded; no partial model folder is ever left)."""
    opts = options or ImportOptions()
    out_dir = Path(out_dir)
    seg_source = _segmenter_source(opts.segmenter)
    sources = {"--diffusion": Path(diffusion), **({"--refine": Path(refine)} if refine is not None else {}),
               **({"--segmenter": seg_source} if seg_source is not None else {})}
    with ModelFolderWriter.open(out_dir, LIDIFF, sources, overwrite) as writer:
        nets = load_nets(diffusion, refine, opts.layout, opts.steps, opts.guidance)
        with writer.staging() as tmp:
            _write_folder(tmp, nets, (diffusion, refine), seg_source, opts.plan_parts)
            writer.publish(tmp)
    return out_dir


def _segmenter_source(segmenter: str | Path | None) -> Path | None:
    """The diffssc model folder whose segmenter labels the input (``none``: no segmenter;
    None: the shipped model, refused naming the folders tried when it is not found)."""
    from diffssc_runtime.model.shipped import shipped_model

    if segmenter == "none":
        return None
    try:
        folder = Path(segmenter) if segmenter is not None else shipped_model()
    except InputError as exc:  # never a silent "none": the imported model would label nothing
        raise InputError(f"--segmenter (default: the shipped model): {exc}; or pass --segmenter none to import "
                         "without one (its completions are then 'unlabeled' unless complete gets --labels)") from None
    from diffssc_runtime.model.folder import DIFFSSC_KINDS, EXAMPLE, model_folder

    manifest = model_folder(folder, DIFFSSC_KINDS, "--segmenter",
                            f"name a diffssc model folder with its own segmenter, e.g. {EXAMPLE}").manifest
    if not (folder / manifest["graphs"]["segmenter"]["file"]).is_file():
        raise InputError(f"--segmenter {folder}: the folder has no segmenter graph of its own (a distilled student "
                         "borrows it); name its base model folder")
    return folder


def _write_folder(tmp: Path, nets: ImportedNets, checkpoints: tuple[str | Path, str | Path | None],
                  seg_source: Path | None, parts: int) -> None:
    """Weights, graphs (each embedding the manifest), the segmenter copy and the manifest."""
    from safetensors.torch import save_file

    from diffssc_runtime.model.manifest import MANIFEST_KEY, file_sha256

    diffusion, refine = checkpoints
    weights = hashlib.sha256()
    for name, module in nets.graphs().items():
        save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(tmp / f"{name}.safetensors"))
        (tmp / f"{name}.safetensors").chmod(0o644)
        weights.update(file_sha256(tmp / f"{name}.safetensors").encode())
    sources = {"diffusion": {"file": Path(diffusion).name, "sha256": file_sha256(Path(diffusion))}}
    if refine is not None:
        sources["refine"] = {"file": Path(refine).name, "sha256": file_sha256(Path(refine))}
    specs = {name: graph_spec(name, lidiff_widths(nets.settings["out_dim"])[4], parts) for name in nets.graphs()}
    core = {
        "format": FORMAT, "format_version": FORMAT_VERSION, **nets.settings, "weights_sha256": weights.hexdigest(),
        "widths": lidiff_widths(nets.settings["out_dim"]), "sources": sources, "plan_parts": parts,
        "graphs": {name: {"file": f"{name}.onnx", "weights": f"{name}.safetensors", "inputs": spec.inputs,
                          "outputs": spec.outputs} for name, spec in specs.items()},
        "semantics": "none: the LiDiff family completes geometry only; the input points are labelled by the "
                     "segmenter (or --labels) and each output point takes its nearest input point's class",
        "segmenter": {"folder": "segmenter", "source": seg_source.name} if seg_source is not None else None,
    }
    meta = {MANIFEST_KEY: json.dumps(core, sort_keys=True)}
    for name, module in nets.graphs().items():
        export_onnx(fold_batchnorm(copy.deepcopy(module).eval()), specs[name], specs[name].dummy(0), tmp / f"{name}.onnx",
                    metadata=meta, leading=GRAPH_LEADING[name])
    if seg_source is not None:
        (tmp / "segmenter").mkdir()
        for f in ("manifest.json", json.loads((seg_source / "manifest.json").read_text())["graphs"]["segmenter"]["file"]):
            shutil.copy2(seg_source / f, tmp / "segmenter" / f)
    files = {f.name: file_sha256(f) for f in sorted(tmp.iterdir()) if f.is_file()}
    atomic_write_bytes(tmp / "manifest.json", (json.dumps({**core, "files": files}, indent=2, sort_keys=True) + "\n").encode())


def random_import(layout: str, out_dir: str | Path, seed: int = 0, plan_parts: int = PLAN_PARTS) -> Path:
    """An imported model of ``layout`` (``lidiff``: 50 steps, guidance 6; ``scorelidar``: 8 steps,
    guidance 2) at the published widths with seeded random weights (speed and memory do not
    depend on the weights): the checkpoints are written as LiDiff's training writes them and
    imported like real ones."""
    import tempfile

    from .lidiff_checkpoint import write_checkpoint

    if layout not in LAYOUTS:
        raise InputError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    torch.manual_seed(seed)
    enc_prefix, den_prefix, _ = LAYOUTS[layout]
    hp = {"diff": {"t_steps": DEFAULTS["t_steps"], "s_steps": LAYOUT_SAMPLING[layout]["steps"],
                   "beta_start": DEFAULTS["beta_start"], "beta_end": DEFAULTS["beta_end"], "beta_func": "linear"},
          "train": {"uncond_w": LAYOUT_SAMPLING[layout]["guidance"]}, "model": {"out_dim": DEFAULTS["out_dim"]},
          "data": {"resolution": RESOLUTION, "num_points": DEFAULTS["num_points"], "max_range": DEFAULTS["max_range"]}}
    with tempfile.TemporaryDirectory() as tmp:
        diff = write_checkpoint(Path(tmp) / "diff_net.ckpt", {enc_prefix: LidiffEncoder(3, DEFAULTS["out_dim"]),
                                                              den_prefix: LidiffDenoiser(3, DEFAULTS["out_dim"])}, hp)
        ref = write_checkpoint(Path(tmp) / "refine_net.ckpt", {REFINE_PREFIX: LidiffRefiner(3, 18)},
                               {"train": {"up_factor": 6}})
        return import_lidiff(diff, out_dir, ref, ImportOptions(layout, segmenter="none", plan_parts=plan_parts),
                             overwrite=True)


def import_main(args: argparse.Namespace) -> int:
    """`diffssc import lidiff`."""
    opts = ImportOptions(args.layout, args.steps, args.guidance, args.segmenter, args.plan_parts)
    out = import_lidiff(args.diffusion, args.out, args.refine, opts, args.overwrite)
    manifest = json.loads((out / "manifest.json").read_text())
    solver = manifest["solver"]
    print(f"imported {manifest['layout']} ({', '.join(manifest['graphs'])}) into {out}: "
          f"DPM-Solver++ {solver['algorithm']} order {solver['solver_order']}, {solver['steps']} steps of T = "
          f"{solver['num_train_timesteps']}, guidance {manifest['guidance']}")
    if manifest.get("skipped_nets"):
        print("skipped nets of the distillation checkpoint: "
              + ", ".join(f"{k} ({v} keys)" for k, v in manifest["skipped_nets"].items()))
    return 0
