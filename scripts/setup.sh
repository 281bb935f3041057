#!/usr/bin/env bash
# Fetches the ONNX Runtime shared library that darf's `ort` binding loads at run time.
#
# The library comes from the `onnxruntime` wheel on PyPI (the only source reachable offline
# through a package mirror) at the version matching ort's API level, and lands in
# `.darf/onnxruntime/`, where darf looks for it. `ORT_DYLIB_PATH` overrides the location.
set -euo pipefail

ORT_VERSION="1.31.1"   # ort 2.0.0-rc.15 speaks ONNX Runtime API 31
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.darf/onnxruntime"
lib="$dest/libonnxruntime.so.$ORT_VERSION"

if [[ -f "$lib" ]]; then
  echo "ONNX Runtime $ORT_VERSION already in $dest"
  exit 0
fi

python="$(command -v python3 || command -v python || true)"
if [[ -z "$python" ]]; then
  echo "setup: python3 with pip is needed to fetch the onnxruntime wheel" >&2
  exit 1
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
echo "Fetching onnxruntime==$ORT_VERSION wheel from PyPI..."
"$python" -m pip download --quiet --no-deps --only-binary=:all: \
  --dest "$tmp" "onnxruntime==$ORT_VERSION"
wheel="$(ls "$tmp"/onnxruntime-*.whl | head -n 1)"

mkdir -p "$dest"
"$python" - "$wheel" "$dest" <<'PY'
import sys, zipfile, os
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        base = os.path.basename(name)
        if name.startswith("onnxruntime/capi/") and base.startswith("libonnxruntime") and ".so" in base:
            with z.open(name) as src, open(os.path.join(dest, base), "wb") as out:
                out.write(src.read())
PY
ln -sf "libonnxruntime.so.$ORT_VERSION" "$dest/libonnxruntime.so"
echo "ONNX Runtime $ORT_VERSION installed in $dest"
