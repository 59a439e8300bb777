"""torch -> ONNX export of one graph per ``GraphSpec``: a single self-contained file
(external_data=False), dynamic axes, ``onnx.checker`` full check."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffssc.config import NETS
from diffssc_runtime.io.files import atomic_path
from diffssc_runtime.model.folder import DIFFSSC, STUDENT

from .checkpoint_set import check_config_set
from .graphs import BuiltGraph, build_graphs, manifest_graph
from .model_folder import ModelFolderWriter
from .onnx_ops import translation_table
from .specs import GraphSpec


class FlatInputs(nn.Module):
    """Adapter: positional tensors named by ``spec.inputs`` -> ``module(*leading, {rest})``.

    Graph modules take ``(features..., maps)``; ONNX wants a flat, named signature. The first
    ``leading`` inputs are passed positionally, the rest as the maps dict.
    """

    def __init__(self, module: nn.Module, names: list[str], leading: int = 1) -> None:
        super().__init__()
        self.module, self.names, self.leading = module, list(names), leading

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        k = self.leading
        return self.module(*tensors[:k], dict(zip(self.names[k:], tensors[k:])))


def export_onnx(
    module: nn.Module, spec: GraphSpec, example: dict[str, np.ndarray], path: str | Path,
    metadata: dict[str, str] | None = None, leading: int = 1,
) -> Path:
    """Export ``module`` to ``path`` (atomically) and run ``onnx.checker`` (full check).

    Args:
        module: torch module, called as ``module(*first_inputs, {name: tensor})`` with the
            first ``leading`` inputs of ``spec.inputs`` positional.
        spec: names, symbolic axes and opset.
        example: example inputs by name (numpy).
        path: target ``.onnx`` file.
        metadata: string key/values stored in the model's ``metadata_props``.
    """
    import onnx

    path = Path(path)
    module = module.eval()
    wrapped = FlatInputs(module, spec.inputs, leading)
    args = tuple(torch.from_numpy(np.ascontiguousarray(example[n])) for n in spec.inputs)
    dynamic = tuple({ax: torch.export.Dim.AUTO for ax in spec.axes.get(n, {})} or None for n in spec.inputs)
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger("torch").setLevel(logging.ERROR)
        program = torch.onnx.export(
            wrapped, args, dynamo=True, external_data=False, opset_version=spec.opset,
            input_names=spec.inputs, output_names=spec.outputs, dynamic_shapes=(dynamic,),
            optimize=False, verbose=False, custom_translation_table=translation_table(),
        )
    model = program.model_proto
    for node in model.graph.node:  # drop exporter debug info (stack traces with local paths): 10x smaller files
        node.doc_string = ""
        del node.metadata_props[:]
    del model.graph.value_info[:]
    for i, name in enumerate(spec.inputs):  # readable symbolic axis names
        dims = model.graph.input[i].type.tensor_type.shape.dim
        for ax, sym in spec.axes.get(name, {}).items():
            if dims[ax].HasField("dim_param") or not dims[ax].HasField("dim_value"):
                dims[ax].dim_param = sym
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    with atomic_path(path) as tmp:
        onnx.save_model(model, str(tmp), save_as_external_data=False)
        onnx.checker.check_model(str(tmp), full_check=True)
    return path


def load_trained(checkpoints: str | Path, borrowed: dict[str, Path] | None = None) -> dict[str, tuple[nn.Module, object]]:
    """``{net: (module in eval mode, config)}`` from ``CHECKPOINTS/{segmenter,diffusion,refiner}``
    run folders (their latest checkpoint) or checkpoint folders; a net in ``borrowed`` is read
    from that checkpoints folder instead (a student's base model)."""
    from diffssc.checkpoint import checkpoint_folder, load_checkpoint
    from diffssc.train import build_model
    from diffssc_runtime.errors import ModelError

    out = {}
    for net in NETS:
        ckpt = load_checkpoint(checkpoint_folder((borrowed or {}).get(net, checkpoints), net), with_state=False)
        model = build_model(net, ckpt.config)
        model.load_state_dict(ckpt.weights)
        out[net] = (model.eval(), ckpt.config)
    classes = {net: cfg.num_classes for net, (_, cfg) in out.items()}
    if len(set(classes.values())) != 1:
        raise ModelError(f"checkpoints disagree on the class count: {classes}")
    return out


def weights_sha256(modules: list[nn.Module]) -> str:
    """Hash of every parameter and buffer (names, shapes and bytes), in a fixed order."""
    import hashlib

    h = hashlib.sha256()
    for m in modules:
        for name, t in sorted(m.state_dict().items()):
            h.update(name.encode())
            h.update(str(tuple(t.shape)).encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def build_manifest(graphs: dict[str, BuiltGraph], sha: str) -> dict:
    """The manifest (see ``diffssc_runtime.model.manifest``): everything the runtime needs to build
    the graph inputs and run the sampler, without torch."""
    from diffssc_runtime.io import classes
    from diffssc_runtime.model.manifest import FORMAT_VERSION
    from diffssc_runtime.sparse.plan import CHUNK, MIN_CHUNK
    from diffssc_runtime.sparse.pyramid import BATCH_STRIDE

    diff_cfg = graphs["denoiser"].config
    seg_cfg, ref_cfg = graphs["segmenter"].config, graphs["refiner"].config
    return {
        "format_version": FORMAT_VERSION,
        "weights_sha256": sha,
        "num_classes": diff_cfg.num_classes,
        "class_names": list(classes.CLASS_NAMES),
        "class_colors_rgb": np.asarray(classes.COLORS_RGB).tolist(),
        "learning_map_inv": [int(v) for v in classes.to_raw(np.arange(diff_cfg.num_classes))],
        "diffusion": diff_cfg.diffusion.to_dict(),
        "sampler": diff_cfg.sampler.to_dict(),
        "guidance": diff_cfg.guidance.to_dict(),
        "upsample": diff_cfg.upsample.to_dict(),
        "refiner": {"k": ref_cfg.refiner.k, "max_offset": ref_cfg.refiner.max_offset},
        "max_range": diff_cfg.data.max_range,
        "sparse": {"chunk_max": CHUNK, "chunk_min": MIN_CHUNK, "batch_stride": BATCH_STRIDE},
        "configs": {"segmenter": seg_cfg.to_dict(), "diffusion": diff_cfg.to_dict(), "refiner": ref_cfg.to_dict()},
        "graphs": {name: manifest_graph(g, diff_cfg.num_classes) for name, g in graphs.items()},
    }


#: the graphs and nets a distilled student borrows from its base (teacher) folder
BASE_GRAPHS = ("segmenter", "refiner")


def distilled_entry(config) -> dict | None:  # noqa: ANN001
    """What a student was distilled for (``config.distill``; None for a model that is not a
    student): its sampler, steps and timesteps, the teacher's sampler and guidance weight, and
    whether the guidance is folded in (one net pass per student step)."""
    from diffssc_runtime.sampling.samplers import make_sampler
    from diffssc_runtime.sampling.schedules import NoiseSchedule

    dc = config.distill
    if not dc.teacher:
        return None
    student = make_sampler(NoiseSchedule(config.diffusion.schedule), config.sampler)
    return {"sampler": config.sampler.name, "steps": student.num_steps, "timesteps": student.timesteps.tolist(),
            "teacher_sampler": dc.teacher_sampler.to_dict(), "teacher_guidance": float(dc.teacher_guidance),
            "guidance_folded": float(dc.teacher_guidance) != 1.0, "method": "step distillation (teacher chain, Eq. D1)"}


def student_base_entry(student_cfg, base: Path, out_dir: Path) -> dict:  # noqa: ANN001
    """The manifest entries of a student folder ``out_dir`` beside its teacher ``base``
    (``sessions.base_folder``), after checking it is the teacher's architecture."""
    import os

    from diffssc_runtime.errors import ModelError
    from diffssc_runtime.model.manifest import read_manifest

    base_manifest = read_manifest(base)
    theirs = base_manifest["configs"]["diffusion"]
    mine = student_cfg.to_dict()
    differ = [k for k in ("num_classes", "denoiser", "condition", "diffusion", "upsample", "data") if
              (mine[k]["max_range"] if k == "data" else mine[k]) != (theirs[k]["max_range"] if k == "data" else theirs[k])]
    if differ:
        raise ModelError(f"the student's diffusion config differs from {base}'s in {differ}: a student runs beside "
                         "its teacher's segmenter and refiner only with the teacher's architecture")
    return {"base": os.path.relpath(base.resolve(), out_dir.resolve()), "base_graphs": list(BASE_GRAPHS),
            "base_weights_sha256": base_manifest["weights_sha256"]}


def _write_weights(tmp: Path, trained: dict, checkpoints: str | Path, nets: tuple[str, ...]) -> list[str]:
    """The training config and torch weights of ``nets`` into ``tmp`` (they travel with the
    model); returns the files written, relative to ``tmp``."""
    import shutil

    from diffssc.checkpoint import checkpoint_folder

    names = []
    for net in nets:
        (tmp / f"config_{net}.json").write_text(trained[net][1].to_json())
        (tmp / "checkpoints" / net).mkdir(parents=True)
        shutil.copyfile(checkpoint_folder(checkpoints, net) / "model.safetensors", tmp / "checkpoints" / net / "model.safetensors")
        (tmp / "checkpoints" / net / "config.json").write_text(trained[net][1].to_json())
        names += [f"config_{net}.json", f"checkpoints/{net}/model.safetensors", f"checkpoints/{net}/config.json"]
    return names


def export_model(checkpoints: str | Path, out_dir: str | Path, seed: int = 0, base: str | Path | None = None,
                 allow_mixed: bool = False, overwrite: bool = False) -> dict:
    """Export the four graphs + manifest into ``out_dir``, with the torch weights of the three
    nets in ``out_dir/checkpoints/{segmenter,diffusion,refiner}/model.safetensors`` (weights and
    config only, no optimizer state), so ``diffssc verify MODEL --checkpoints MODEL/checkpoints``
    and fine-tuning (``diffssc train --init``) work from the model folder alone.

    With ``base`` (a model folder: the teacher of the student in ``CHECKPOINTS/diffusion``) the
    folder holds only the student's condition and denoiser graphs and weights; its manifest
    names the base (``sessions.base_folder``), whose segmenter and refiner it runs.

    The folder is written by one ``model_folder.ModelFolderWriter``: ``out_dir`` is checked
    (not a file, not the ``checkpoints`` or ``base`` folder nor holding one, writable) and locked
    before any net is loaded, and everything is written to a temporary folder of this writer
    next to it first. A model folder of the same kind (a re-export) is updated in place: each
    file moved in with an atomic rename, the manifest last (a reader that catches a
    half-replaced folder gets a clear weights-hash mismatch, never a silent mix), its other files
    (a model card, scripts) kept. A folder of another kind (an imported LiDiff model; a student
    over a full model or the reverse) is refused unless ``overwrite``, which replaces the folder
    whole; a non-empty folder that is not a model folder is refused, and so is a set of
    checkpoints whose configs disagree (``checkpoint_set``; ``allow_mixed``).
    """
    out_dir = Path(out_dir)
    sources = {"--checkpoints": Path(checkpoints), **({"--base": Path(base)} if base is not None else {})}
    kind = DIFFSSC if base is None else STUDENT
    with ModelFolderWriter.open(out_dir, kind, sources, overwrite, update=True) as writer:
        return _export_into(writer, checkpoints, seed, base, allow_mixed)


def _export_into(writer: ModelFolderWriter, checkpoints: str | Path, seed: int, base: str | Path | None,
                 allow_mixed: bool) -> dict:
    """The export of ``export_model`` into the folder ``writer`` holds."""
    import json
    import os

    from diffssc_runtime.model.manifest import MANIFEST_KEY, file_sha256

    borrowed = {net: Path(base) / "checkpoints" for net in BASE_GRAPHS} if base is not None else {}
    own_nets = tuple(n for n in NETS if n not in borrowed)
    trained = load_trained(checkpoints, borrowed)
    check_config_set({net: cfg for net, (_, cfg) in trained.items()}, allow_mixed)
    base_entry = {} if base is None else student_base_entry(trained["diffusion"][1], Path(base), writer.folder)
    graphs = build_graphs(trained)
    sha = weights_sha256([trained[n][0] for n in NETS])
    manifest = {**build_manifest(graphs, sha), **base_entry}
    if (distilled := distilled_entry(trained["diffusion"][1])) is not None:
        manifest["distilled"] = distilled
    text = json.dumps(manifest, indent=2, sort_keys=True)
    with writer.staging() as tmp:
        names = []
        for name, g in graphs.items():
            if name in base_entry.get("base_graphs", ()):
                continue  # run from the base folder
            export_onnx(g.module, g.spec, g.spec.dummy(seed), tmp / f"{name}.onnx", {MANIFEST_KEY: text}, g.leading)
            names.append(f"{name}.onnx")
        names += _write_weights(tmp, trained, checkpoints, own_nets)
        # manifest.json adds the sha256 of each graph file (they embed the manifest without it)
        manifest = {**manifest, "files": {n: file_sha256(tmp / n) for n in names if n.endswith(".onnx")}}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        for name in names + ["manifest.json"]:
            os.chmod(tmp / name, 0o644)
        writer.publish(tmp, names + ["manifest.json"])
    return manifest


def export_main(args) -> int:  # noqa: ANN001
    """``diffssc export --checkpoints DIR --out MODEL [--precision ...]`` or ``--model MODEL --precision ...``."""
    from diffssc_runtime.errors import InputError

    from .precision import write_variants

    if args.checkpoints is not None:
        if not args.out:
            raise InputError("export --checkpoints needs --out (the model folder to write)")
        model = args.out
        if getattr(args, "base", None) and args.precision:
            raise InputError("export --base writes a student's fp32 graphs only; its int8 / fp16 variants are not "
                             "supported in this release (drop --precision)")
        manifest = export_model(args.checkpoints, model, base=getattr(args, "base", None),
                                allow_mixed=bool(getattr(args, "allow_mixed", False)),
                                overwrite=bool(getattr(args, "overwrite", False)))
        print(f"exported {len(manifest['files'])} graphs to {model} (weights {manifest['weights_sha256'][:12]})")
    else:
        if getattr(args, "base", None):
            raise InputError("export --base writes a student from --checkpoints (a folder whose diffusion/ is the student)")
        if getattr(args, "overwrite", False):
            raise InputError("export --overwrite replaces the --out of an export from --checkpoints; --model only adds "
                             "variants to its folder (drop --overwrite)")
        if not args.precision:
            raise InputError("export --model adds variants to a model folder: name them with --precision int8 fp16")
        model = args.model
    if args.precision:
        manifest = write_variants(model, args.precision, "--out" if args.checkpoints is not None else "--model")
        print(f"wrote the {', '.join(args.precision)} variants to {model} ({len(manifest['files'])} graph files)")
    return 0
