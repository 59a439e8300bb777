"""The runtime imports, builds kernel maps and runs its numpy code with torch blocked."""

from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    sys.modules["torch"] = None  # any `import torch` now raises ImportError
    import numpy as np
    import diffssc_commands, diffssc_runtime
    for pkg in (diffssc_runtime, diffssc_commands):  # the library and the command handlers
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            importlib.import_module(info.name)
    import diffssc.cli  # the console script is torch-free too
    from diffssc_runtime.sparse.pyramid import build_pyramid
    rng = np.random.default_rng(0)
    py = build_pyramid(rng.normal(size=(5000, 3)) * 5, 0.2, 4)
    assert py.tensors["subm_s1_unperm"].shape[0] == py.num_voxels[0]
    assert "torch" not in {m.split(".")[0] for m, v in sys.modules.items() if v is not None}
    print("ok")
    """
)


def test_runtime_without_torch():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
