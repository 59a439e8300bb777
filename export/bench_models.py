"""Models with seeded random weights for the benchmarks at a named config's scale.

``diffssc bench step|pipeline --config paper`` measures the paper's network sizes without a
trained paper model: speed and memory do not depend on the weights. The three nets are built
with ``torch.manual_seed(seed)``, saved as step-0 checkpoints and exported like a trained
model, into a cache folder keyed by the resolved config, the seed and the model format version
(``$DIFFSSC_CACHE``, else ``~/.cache/diffssc``); a second run reuses it.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

__all__ = ["cache_root", "random_model"]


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

    from diffssc_runtime.sessions import FORMAT_VERSION, read_manifest

    from .onnx_export import export_model
    from .precision import write_variants

    cfg = load_config(config)
    key = hashlib.sha256(f"{cfg.to_json()}\nseed={seed}\nformat={FORMAT_VERSION}".encode()).hexdigest()[:12]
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
