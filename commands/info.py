"""``diffssc info MODEL_DIR``: print a model folder's manifest (validated)."""

from __future__ import annotations

import argparse
import json

from diffssc_runtime.sessions import read_manifest


def info_main(args: argparse.Namespace) -> int:
    """``diffssc info MODEL_DIR``: print the manifest."""
    manifest = read_manifest(args.model_dir)
    print(json.dumps(manifest, indent=2, sort_keys=True))
    return 0
