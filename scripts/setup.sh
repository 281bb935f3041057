#!/usr/bin/env bash
# Fetches the ONNX Runtime shared library that darf's `ort` binding loads at run time.
#
# The library comes from the `onnxruntime` wheel on PyPI (the only source reachable offline
# through a package mirror) at the version matching ort's API level, and lands in
# `.darf/onnxruntime/`, where darf looks for it. `ORT_DYLIB_PATH` overrides the location. On an
# x86-64 CPU without VNNI it also makes the depth net's int8 copy for it in `.darf/models/`.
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

# Where the CPU has no VNNI, ONNX Runtime's int8 kernels saturate on the shared int8 depth net:
# make a copy quantized with 7-bit weights from the fp32 net (scripts/quantize_depth.py), which
# darf takes there instead of the fp32 net. Optional: without it darf runs the fp32 net.
quantize_depth() {
  local models="${DARF_MODELS:-$root/../shared/models}"
  local frames="$root/../shared/data/kitti/image_2"
  # The name darf looks for (runtime::DEPTH_REDUCED_RANGE_FILE).
  local out="$root/.darf/models/rtmonodepth_s_dyn_int8_rr.onnx"
  if [[ "$(uname -m)" != x86_64 || -f "$out" ]] || grep -qE 'avx512_vnni|avx_vnni' /proc/cpuinfo 2>/dev/null; then
    return 0
  fi
  if [[ ! -f "$models/rtmonodepth_s_dyn.onnx" || ! -d "$frames" ]]; then
    echo "setup: no $models/rtmonodepth_s_dyn.onnx or $frames: the fp32 depth net serves this CPU"
    return 0
  fi
  echo "Quantizing the depth net for this CPU (no VNNI)..."
  if "$python" -m pip install --quiet --disable-pip-version-check --target "$tmp/py" \
      --find-links "$tmp" "onnxruntime==$ORT_VERSION" onnx pillow \
    && PYTHONPATH="$tmp/py" "$python" "$root/scripts/quantize_depth.py" \
      "$models/rtmonodepth_s_dyn.onnx" "$frames" "$out"; then
    echo "depth net for CPUs without VNNI in $out"
  else
    echo "setup: quantizing the depth net failed; the fp32 depth net serves this CPU" >&2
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
quantize_depth
