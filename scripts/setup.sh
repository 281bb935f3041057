#!/usr/bin/env bash
# Fetches the ONNX Runtime shared library that darf's `ort` binding loads at run time.
#
# The library comes from the `onnxruntime` wheel on PyPI (the only source reachable offline
# through a package mirror) at the version matching ort's API level, and lands in
# `.darf/onnxruntime/`, where darf looks for it. `ORT_DYLIB_PATH` overrides the location. It also
# picks the depth net's fastest accurate variant for this CPU into `.darf/models/`.
set -euo pipefail

ORT_VERSION="1.31.1"   # ort 2.0.0-rc.15 speaks ONNX Runtime API 31
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.darf/onnxruntime"
lib="$dest/libonnxruntime.so.$ORT_VERSION"

python="$(command -v python3 || command -v python || true)"
if [[ -z "$python" ]]; then
  echo "setup: python3 with pip is needed to fetch the onnxruntime wheel" >&2
  exit 1
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# The depth net's variants (scripts/depth_variants.py: the shared fp32 and int8 nets, copies
# with their last decoder stage at half resolution, copies quantized with 7-bit weights) are
# checked on the labelled KITTI frames and timed on this CPU; the fastest that ranges as well
# as the fp32 net becomes the preset's default. Optional: without it darf takes the shared nets.
pick_depth() {
  local models="${DARF_MODELS:-$root/../shared/models}"
  local kitti="$root/../shared/data/kitti"
  # The name darf looks for (runtime::DEPTH_SETUP_FILE).
  local out="$root/.darf/models/rtmonodepth.onnx"
  if [[ -f "$out" ]]; then
    echo "Depth net for this CPU already in $out"
    return 0
  fi
  if [[ ! -f "$models/rtmonodepth_s_dyn.onnx" || ! -d "$kitti/image_2" ]]; then
    echo "setup: no $models/rtmonodepth_s_dyn.onnx or $kitti/image_2: darf takes the shared depth nets"
    return 0
  fi
  echo "Choosing the depth net for this CPU..."
  if "$python" -m pip install --quiet --disable-pip-version-check --target "$tmp/py" \
      --find-links "$tmp" "onnxruntime==$ORT_VERSION" onnx pillow \
    && PYTHONPATH="$tmp/py" "$python" "$root/scripts/depth_variants.py" "$models" "$kitti" "$root/.darf/models"; then
    echo "depth net for this CPU in $out"
  else
    echo "setup: choosing the depth net failed; darf takes the shared depth nets" >&2
  fi
}

if [[ -f "$lib" ]]; then
  echo "ONNX Runtime $ORT_VERSION already in $dest"
else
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
fi
pick_depth
