"""Models with seeded random weights for the benchmarks at a named config's scale.

``diffssc bench step|pipeline --config paper`` measures the paper's network sizes without a
trained paper model: speed and memory do not depend on the weights. The three nets are built
with ``torch.manual_seed(seed)``, saved as step-0 checkpoints and exported like a trained
model, into a cache folder keyed by the resolved config, the seed, the model format version
and the source of the nets and the exporter (``$DIFFSSC_CACHE``, else ``~/.cache/diffssc``); a
second run reuses it, and a change to the code that builds the graphs exports anew.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

__all__ = ["cache_root", "random_model"]


#: The modules whose source decides the exported graphs' structure (the nets, the sparse ops and
#: the exporter; a package stands for all its files). A change to one exports the models anew.
_GRAPH_SOURCES = ("diffssc.models", "diffssc.sparse", "diffssc.config", "diffssc_export.onnx_export",
                  "diffssc_export.onnx_ops", "diffssc_export.specs", "diffssc_export.precision",
                  "diffssc_export.lidiff_export", "diffssc_export.lidiff_checkpoint")
#: Configs that name an imported LiDiff-family architecture (``lidiff_export.random_import``).
LIDIFF_CONFIGS = ("lidiff", "scorelidar")


def _source_digest() -> str:
    """SHA-256 of the syntax trees of :data:`_GRAPH_SOURCES` (comments and layout do not count)."""
    import ast
    import importlib

    h = hashlib.sha256()
    for name in _GRAPH_SOURCES:
        path = Path(importlib.import_module(name).__file__)
        for file in sorted(path.parent.glob("*.py")) if path.name == "__init__.py" else [path]:
            h.update(f"{name}/{file.name}\n".encode())
            h.update(ast.dump(ast.parse(file.read_text())).encode())
    return h.hexdigest()


def cache_root() -> Path:
    """``$DIFFSSC_CACHE``, else ``~/.cache/diffssc``."""
    env = os.environ.get("DIFFSSC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "diffssc"


def random_model(config: str, seed: int = 0, cache: Path | None = None, precision: str = "fp32") -> Path:
    """The model folder of ``config`` (a name or a JSON file) with seeded random weights; with a
    ``precision`` other than fp32 its variant is written into the folder when missing."""
    import torch

    from diffssc.checkpoint import save_checkpoint
    from diffssc.config import NETS, load_config
    from diffssc.tasks import build_model
    from diffssc_runtime.model.manifest import FORMAT_VERSION, read_manifest

    from .onnx_export import export_model
    from .precision import write_variants

    if config in LIDIFF_CONFIGS:
        folder = _random_lidiff(config, seed, cache)
        from diffssc_runtime.lidiff.manifest import read_lidiff_manifest

        if precision != "fp32" and precision not in read_lidiff_manifest(folder).get("variants", {}):
            from .precision import write_variants

            write_variants(folder, [precision])
        return folder
    cfg = load_config(config)
    key = hashlib.sha256(f"{cfg.to_json()}\nseed={seed}\nformat={FORMAT_VERSION}\nsource={_source_digest()}".encode())
    key = key.hexdigest()[:12]
    folder = (cache or cache_root()) / "bench-models" / f"{Path(config).stem}-{key}"
    if not (folder / "manifest.json").is_file():
        folder.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder.parent) as tmp:
            for net in NETS:
                torch.manual_seed(seed)
                model = build_model(net, cfg)
                save_checkpoint(Path(tmp) / net, net, 0, model, torch.optim.SGD(model.parameters(), lr=0.0), cfg)
            export_model(tmp, folder, seed)
    if precision != "fp32" and precision not in read_manifest(folder).get("variants", {}):
        write_variants(folder, [precision])
    return folder


def _random_lidiff(layout: str, seed: int, cache: Path | None) -> Path:
    """The cached random-weight import of ``layout`` (``random_model``'s LiDiff branch)."""
    from diffssc_runtime.lidiff.manifest import FORMAT_VERSION

    from .lidiff_export import random_import

    key = hashlib.sha256(f"{layout}\nseed={seed}\nformat={FORMAT_VERSION}\nsource={_source_digest()}".encode())
    folder = (cache or cache_root()) / "bench-models" / f"{layout}-{key.hexdigest()[:12]}"
    if not (folder / "manifest.json").is_file():
        folder.parent.mkdir(parents=True, exist_ok=True)
        random_import(layout, folder, seed)
    return folder
