"""Makes the int8 copy of RT-MonoDepth-S for CPUs without VNNI.

The shared int8 net was quantized with 8-bit weights; without VNNI, ONNX Runtime's x86-64 int8
kernels add u8 x s8 products in 16 bits and saturate, so its metres drift there. Weights
quantized to 7 bits (`reduce_range`) cannot saturate: on an AMD EPYC without VNNI this copy's
depth differs from fp32's by 4 % (median) against 6.8 % for the shared int8 net, at 1.34x
fp32's speed.

usage: quantize_depth.py FP32_MODEL CALIBRATION_IMAGE_DIR OUTPUT
"""

import glob
import os
import sys

import numpy as np
import onnx
from PIL import Image
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

# The net's input size and the shared int8 net's calibration frames (KITTI 000000-000019).
WIDTH, HEIGHT = 640, 192
CALIBRATION_FRAMES = 20


class Frames(CalibrationDataReader):
    def __init__(self, input_name, paths):
        self.input_name = input_name
        self.paths = iter(paths)

    def get_next(self):
        path = next(self.paths, None)
        if path is None:
            return None
        image = Image.open(path).convert("RGB").resize((WIDTH, HEIGHT), Image.BILINEAR)
        x = (np.asarray(image, dtype=np.float32) / 255.0).transpose(2, 0, 1)[None]
        return {self.input_name: np.ascontiguousarray(x)}


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    source, image_dir, output = sys.argv[1:]
    paths = sorted(glob.glob(os.path.join(image_dir, "*.png")))[:CALIBRATION_FRAMES]
    if len(paths) < CALIBRATION_FRAMES:
        sys.exit(f"{image_dir}: {CALIBRATION_FRAMES} calibration frames (*.png) needed, found {len(paths)}")
    os.makedirs(os.path.dirname(os.path.abspath(output)), exist_ok=True)
    prepared, partial = output + ".pre.onnx", output + ".part"
    try:
        quant_pre_process(source, prepared)
        input_name = onnx.load(prepared).graph.input[0].name
        quantize_static(
            prepared,
            partial,
            Frames(input_name, paths),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            reduce_range=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
        # Only a finished file gets the name darf looks for.
        os.replace(partial, output)
    finally:
        for leftover in (prepared, partial):
            if os.path.exists(leftover):
                os.remove(leftover)
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
