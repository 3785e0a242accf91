#!/usr/bin/env bash
# Build MinkowskiEngine 0.5.4 from the PyPI sdist into a cached wheel and install it.
#
# PyPI only has the 2021 sdist, whose setup.py cannot run under pip's normal
# metadata step; the recipe below is the one documented in docs/install.md.
# Usage: scripts/build_minkowski.sh PYTHON CACHE_DIR
# Builds CPU-only unless torch sees a CUDA device (then the CUDA kernels too).
set -euo pipefail
PY="$(realpath -s "${1:?python interpreter}")"
CACHE="${2:?wheel cache dir}"
mkdir -p "$CACHE"
CACHE="$(cd "$CACHE" && pwd)"

if "$PY" -c "import MinkowskiEngine" >/dev/null 2>&1; then
    echo "MinkowskiEngine already installed"
    exit 0
fi

# Wheels are specific to the torch build (CPU vs CUDA) they were compiled against.
TAG="$("$PY" -c 'import torch; print(torch.__version__.replace("+", "_"))')"
WHEEL_DIR="$CACHE/minkowski-$TAG"
if ! ls "$WHEEL_DIR"/*.whl >/dev/null 2>&1; then
    WORK="$(mktemp -d)"
    trap 'rm -rf "$WORK"' EXIT
    "$PY" -m pip install -q ninja setuptools wheel
    (cd "$WORK" && SETUPTOOLS_USE_DISTUTILS=stdlib "$PY" -m pip download -q --no-deps \
        --no-binary :all: --no-build-isolation -d . MinkowskiEngine==0.5.4)
    tar -xzf "$WORK"/MinkowskiEngine-0.5.4.tar.gz -C "$WORK"
    SRC="$WORK/MinkowskiEngine-0.5.4"
    # Python 3.10 removed the ABC aliases from `collections` (the sdist predates that):
    # move Sequence & co. to collections.abc, keep e.g. namedtuple where it was.
    "$PY" - "$SRC" <<'PATCH'
import pathlib, re, sys
ABC = {"Sequence", "Mapping", "Iterable", "MutableMapping", "Callable"}
for path in pathlib.Path(sys.argv[1]).rglob("*.py"):
    text = path.read_text()
    def fix(match):
        names = [n.strip() for n in match.group(1).split(",")]
        keep, moved = [n for n in names if n not in ABC], [n for n in names if n in ABC]
        lines = ([f"from collections import {', '.join(keep)}"] if keep else []) + (
            [f"from collections.abc import {', '.join(moved)}"] if moved else [])
        return "\n".join(lines)
    new = re.sub(r"^from collections import ([^\n(]+)$", fix, text, flags=re.M)
    if new != text:
        path.write_text(new)
PATCH
    FLAGS=(--blas=openblas)
    if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
        FLAGS+=(--cpu_only)
    fi
    echo "building MinkowskiEngine (${FLAGS[*]}); this takes several minutes"
    (cd "$SRC" && MAX_JOBS="$(nproc)" SETUPTOOLS_USE_DISTUTILS=stdlib "$PY" setup.py -q bdist_wheel "${FLAGS[@]}")
    rm -rf "$WHEEL_DIR" "$WHEEL_DIR.tmp"
    mkdir -p "$WHEEL_DIR.tmp"
    cp "$SRC"/dist/*.whl "$WHEEL_DIR.tmp"/
    mv "$WHEEL_DIR.tmp" "$WHEEL_DIR"
fi
"$PY" -m pip install -q --no-deps "$WHEEL_DIR"/*.whl
"$PY" -c "import MinkowskiEngine as ME; print('MinkowskiEngine', ME.__version__)"
