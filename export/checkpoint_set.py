"""The checkpoints of one export belong together, and ``verify`` checks the ones it was made from.

A model folder runs its segmenter, diffusion nets and refiner as one pipeline, so their configs
must agree on everything a deployed scan passes between them: the classes, the range, the
diffusion schedule and logit map, the upsampling and every architecture section. They may
differ in how they were trained (``training``, ``distill``, the training-data part of ``data``), in
``name`` and in the default ``sampler`` (a distilled student's). :func:`config_mismatches` lists
the rest; ``diffssc export`` refuses a set with any unless ``--allow-mixed`` (each graph keeps
its own config in the manifest, so a deliberate mix still runs as trained).

``diffssc verify`` checks the checkpoints against the manifest before the long checks: checkpoints
of another config are refused at once (``check_export_configs``), and checkpoints whose weights
are not the export's (another training run, an edited tensor) get the fast per-graph checks, which
show where they differ, but not the sampling loops. Both used to run the whole 15-minute parity
suite before they failed.
"""

from __future__ import annotations

from typing import Any

from diffssc_runtime.config_base import differences
from diffssc_runtime.errors import ModelError

#: Config sections that may differ between the nets of one export.
FREE_SECTIONS = ("training", "distill", "name", "sampler")
#: Keys of ``data`` that only shape training crops and splits (``max_range`` must agree).
FREE_DATA_KEYS = ("crop_size", "crop_margin", "train_sequences", "val_sequences", "val_frames")


def _deployed(config: Any) -> dict[str, Any]:
    """The part of a config (a ``Config`` or its dict) that a deployed model depends on."""
    full = config if isinstance(config, dict) else config.to_dict()
    d = {k: v for k, v in full.items() if k not in FREE_SECTIONS}
    d["data"] = {k: v for k, v in d.get("data", {}).items() if k not in FREE_DATA_KEYS}
    return d


def config_mismatches(configs: dict[str, Any]) -> list[str]:
    """``["segmenter vs diffusion: section.key: a -> b", ...]``: where the deployed part of each
    net's config differs from the first net's."""
    names = list(configs)
    first = _deployed(configs[names[0]])
    return [f"{names[0]} vs {net}: {d}" for net in names[1:] for d in differences(first, _deployed(configs[net]))]


def check_config_set(configs: dict[str, Any], allow_mixed: bool = False) -> None:
    """Refuse checkpoints trained with configs that disagree (``--allow-mixed``: accept them)."""
    mismatches = config_mismatches(configs)
    if mismatches and not allow_mixed:
        more = f"; ... {len(mismatches) - 5} more" if len(mismatches) > 5 else ""
        raise ModelError(
            f"the checkpoints were trained with different configs ({'; '.join(mismatches[:5])}{more}); export a "
            "set trained with one config, or pass --allow-mixed to export this mix (each graph keeps its own config)"
        )


def check_export_configs(manifest: dict[str, Any], configs: dict[str, Any], checkpoints: Any) -> None:
    """Refuse to verify a model folder against checkpoints trained with another config than the
    one each net was exported with (``manifest["configs"]``): their graphs cannot match, and the
    parity suite would run for minutes before it said so."""
    diffs = [f"{net}: {d}" for net, cfg in configs.items() if net in manifest.get("configs", {})
             for d in differences(_deployed(manifest["configs"][net]), _deployed(cfg))]
    if diffs:
        raise ModelError(
            f"--checkpoints {checkpoints}: trained with another config than the model folder was exported with "
            f"({'; '.join(diffs[:5])}{'; ...' if len(diffs) > 5 else ''}); verify against the checkpoints of "
            "that export (MODEL/checkpoints), or export these first"
        )


def source_mismatch(manifest: dict[str, Any], sha: str, checkpoints: Any) -> str | None:
    """The failure line when the checkpoints' weight hash ``sha`` is not the manifest's (the
    per-graph checks then show where they differ; the long sampling loops are skipped)."""
    if sha == manifest.get("weights_sha256"):
        return None
    return (f"--checkpoints {checkpoints}: these weights (sha256 {sha[:12]}) are not the ones the model folder was "
            f"exported from ({str(manifest.get('weights_sha256'))[:12]}); the sampling loops were not run")
