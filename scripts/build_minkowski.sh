#!/usr/bin/env bash
# Build a CPU-only MinkowskiEngine 0.5.4 wheel against the torch of a venv, cache it in
# build/minkowski/TORCH_VERSION/ (ignored) and in the machine's cache
# (${DIFFSSC_CACHE:-~/.cache/diffssc}/minkowski/TORCH_VERSION/, so a fresh clone on the same
# machine reuses it), and install it into that venv. MinkowskiEngine is only the reference of
# the LiDiff import's parity tests (tests/test_lidiff_minkowski.py); nothing else needs it.
#
# Usage: scripts/build_minkowski.sh [VENV]   (default: .venv)
set -euo pipefail

ME_VERSION=0.5.4
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$(cd "${1:-$ROOT/.venv}" && pwd)"
PY="$VENV/bin/python"
TORCH_VERSION="$("$VENV/bin/python" -c "import torch; print(torch.__version__)" 2>/dev/null || true)"
[[ -n "$TORCH_VERSION" ]] || { echo "torch is not installed in $VENV" >&2; exit 1; }
# The extension links against this torch's C++ ABI: one wheel per torch version.
CACHE="$ROOT/build/minkowski/$TORCH_VERSION"
MACHINE_CACHE="${DIFFSSC_CACHE:-$HOME/.cache/diffssc}/minkowski/$TORCH_VERSION"
# setup.py runs `pip uninstall MinkowskiEngine` itself: make that the venv's pip.
export PATH="$VENV/bin:$PATH"

# System packages: compiler toolchain and OpenBLAS (libopenblas0 is a run-time dependency).
missing=()
for pkg in build-essential libopenblas-dev; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
    SUDO=""
    [[ $(id -u) -eq 0 ]] || SUDO="sudo"
    $SUDO apt-get update
    $SUDO apt-get install -y "${missing[@]}"
fi

# New setuptools lower-cases the wheel name (minkowskiengine-*.whl).
shopt -s nocaseglob nullglob
wheels=("$CACHE"/MinkowskiEngine-*.whl)
if ! ((${#wheels[@]})); then
    cached=("$MACHINE_CACHE"/MinkowskiEngine-*.whl)
    if ((${#cached[@]})); then
        mkdir -p "$CACHE" && cp "${cached[0]}" "$CACHE/"
        wheels=("$CACHE"/MinkowskiEngine-*.whl)
    fi
fi

if ((${#wheels[@]})); then
    echo "Using cached wheel ${wheels[0]}"
else
    WORK="$(mktemp -d)"
    trap 'rm -rf "$WORK"' EXIT

    # Fetch the sdist. pip cannot build its metadata (setup.py needs build flags),
    # so the download "fails"; --no-clean keeps the unpacked source tree.
    mkdir -p "$WORK/tmp"
    TMPDIR="$WORK/tmp" "$PY" -m pip download "MinkowskiEngine==$ME_VERSION" \
        --no-deps --no-binary :all: --no-build-isolation --no-clean -d "$WORK/dl" \
        >"$WORK/download.log" 2>&1 || true
    init="$(find "$WORK/tmp" -path '*/MinkowskiEngine/__init__.py' -print -quit)"
    if [[ -z "$init" ]] || ! grep -q "__version__ = \"$ME_VERSION\"" "$init"; then
        cat "$WORK/download.log" >&2
        echo "Could not fetch the MinkowskiEngine $ME_VERSION sdist" >&2
        exit 1
    fi
    SRC="$(dirname "$(dirname "$init")")"

    # Python >= 3.10: Sequence lives in collections.abc only.
    grep -rlE '^from collections import Sequence' --include='*.py' "$SRC" | xargs -r sed -i -E \
        -e 's/^from collections import Sequence$/from collections.abc import Sequence/' \
        -e 's/^from collections import Sequence, (.*)$/from collections.abc import Sequence\nfrom collections import \1/'

    (
        cd "$SRC"
        export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
        "$PY" setup.py bdist_wheel --cpu_only --blas=openblas -d "$WORK/dist"
    )

    # Strip debug info from the extension (about 72 MB -> 1.2 MB); `wheel pack` rewrites RECORD.
    "$PY" -m pip install -q --target "$WORK/wheeltool" wheel
    built=("$WORK"/dist/MinkowskiEngine-*.whl)
    ((${#built[@]})) || { echo "setup.py produced no wheel" >&2; exit 1; }
    PYTHONPATH="$WORK/wheeltool" "$PY" -m wheel unpack -d "$WORK/unpacked" "${built[0]}"
    find "$WORK/unpacked" -name '*.so' -exec strip --strip-debug {} +
    mkdir -p "$CACHE"
    PYTHONPATH="$WORK/wheeltool" "$PY" -m wheel pack -d "$CACHE" "$WORK"/unpacked/*/
    wheels=("$CACHE"/MinkowskiEngine-*.whl)
    mkdir -p "$MACHINE_CACHE" && cp "${wheels[0]}" "$MACHINE_CACHE/"
fi

"$PY" -m pip install --no-deps --force-reinstall "${wheels[0]}"
(cd / && "$PY" -c "import MinkowskiEngine as ME; print('MinkowskiEngine', ME.__version__)")
