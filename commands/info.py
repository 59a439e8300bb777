"""``diffssc info MODEL_DIR``: print a model folder's manifest (validated): a diffssc export
or an imported LiDiff-family folder."""

from __future__ import annotations

import argparse
import json

from diffssc_runtime.lidiff.manifest import is_lidiff_model, read_lidiff_manifest
from diffssc_runtime.model.manifest import read_manifest


def info_main(args: argparse.Namespace) -> int:
    """``diffssc info MODEL_DIR``: print the manifest."""
    read = read_lidiff_manifest if is_lidiff_model(args.model_dir) else read_manifest
    print(json.dumps(read(args.model_dir), indent=2, sort_keys=True))
    return 0
