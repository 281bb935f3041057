"""Picks the RT-MonoDepth-S file for this CPU: the fastest of its variants that ranges the
labelled KITTI frames as well as the fp32 net.

The variants:
- `fp32`: the shared fp32 net.
- `half`: the same net with its last decoder stage (two 3x3 convolutions on 16 channels at
  the input's resolution, after a nearest-neighbour 2x upsampling) run at half resolution, its
  disparity upsampled bilinearly afterwards. That stage is about a fifth of the net's time.
- `int8`, `int8-half`: the shared int8 net, and the same cut of it. Without VNNI, ONNX
  Runtime's x86-64 int8 kernels add u8 x s8 products in 16 bits and saturate on it, and its
  metres drift; the accuracy check below then refuses it.
- `int8-rr`, `half-int8-rr`: `fp32` and `half` quantized with 7-bit weights (`reduce_range`),
  which cannot saturate.

Each is checked on the labelled frames (the median depth over the middle of each labelled box
against the label's distance, median relative error) and kept if that error is at most
`TOLERANCE` above the fp32 net's; the kept ones are timed interleaved on one frame, with
darf's session options (a thread per core, no spinning), and the fastest is copied to
`OUT_DIR/rtmonodepth.onnx`, where darf takes it as the preset's default. The measurements go
to `OUT_DIR/rtmonodepth.json`.

usage: depth_variants.py MODELS_DIR KITTI_DIR OUT_DIR
"""

import glob
import json
import os
import shutil
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper
from PIL import Image
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

# The net's input size, and the shared int8 net's calibration frames (KITTI 000000-000019).
WIDTH, HEIGHT = 640, 192
CALIBRATION_FRAMES = 20
# How much larger than the fp32 net's a variant's median error may be (absolute, 1 point).
TOLERANCE = 0.01
# Untimed runs first, then interleaved timed rounds.
WARM_UP, ROUNDS = 3, 15
# KITTI labels a variant is checked on (KITTI's moderate difficulty): these classes, at most
# partly occluded and 30 % truncated, at least this many pixels tall.
CLASSES = {"Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram"}
MIN_HEIGHT_PX = 25


def net_input(path):
    image = Image.open(path).convert("RGB")
    resized = image.resize((WIDTH, HEIGHT), Image.BILINEAR)
    x = (np.asarray(resized, dtype=np.float32) / 255.0).transpose(2, 0, 1)[None]
    return np.ascontiguousarray(x), image.size


class Frames(CalibrationDataReader):
    def __init__(self, input_name, paths):
        self.input_name = input_name
        self.paths = iter(paths)

    def get_next(self):
        path = next(self.paths, None)
        return None if path is None else {self.input_name: net_input(path)[0]}


def cut_last_stage(source, output):
    """`source` with its last nearest-neighbour Resize removed and its output upsampled 2x."""
    model = onnx.load(source)
    graph = model.graph
    resizes = [n for n in graph.node if n.op_type == "Resize"]
    if not resizes:
        raise ValueError(f"{source}: no Resize to cut")
    last = resizes[-1]
    for node in graph.node:
        node.input[:] = [last.input[0] if name == last.output[0] else name for name in node.input]
    graph.node.remove(last)
    out = graph.output[0].name
    low = out + "_half"
    for node in graph.node:
        node.output[:] = [low if name == out else name for name in node.output]
    graph.initializer.append(numpy_helper.from_array(np.array([1, 1, 2, 2], dtype=np.float32), "half_up_scales"))
    graph.node.append(
        helper.make_node("Resize", [low, "", "half_up_scales"], [out], mode="linear", coordinate_transformation_mode="half_pixel")
    )
    onnx.checker.check_model(model)
    onnx.save(model, output)


def quantize_reduced_range(source, output, paths, work):
    prepared = os.path.join(work, "pre.onnx")
    quant_pre_process(source, prepared)
    input_name = onnx.load(prepared).graph.input[0].name
    quantize_static(
        prepared,
        output,
        Frames(input_name, paths),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        reduce_range=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
    )


def session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = os.cpu_count() or 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def depth_m(disparity):
    return 5.4 / (0.01 + 9.99 * disparity)


def labels(path):
    boxes = []
    for line in open(path):
        f = line.split()
        if len(f) < 15 or f[0] not in CLASSES:
            continue
        truncated, occluded = float(f[1]), int(f[2])
        x1, y1, x2, y2 = map(float, f[4:8])
        z = float(f[13])
        if truncated <= 0.3 and occluded <= 1 and y2 - y1 >= MIN_HEIGHT_PX and z > 0:
            boxes.append((x1, y1, x2, y2, z))
    return boxes


def median_error(sess, frames):
    name = sess.get_inputs()[0].name
    errors = []
    for x, (w, h), boxes in frames:
        depth = depth_m(sess.run(None, {name: x})[0][0, 0])
        sx, sy = depth.shape[1] / w, depth.shape[0] / h
        for x1, y1, x2, y2, z in boxes:
            # The middle of the box: the object's own pixels, not the background around it.
            cx0, cx1 = x1 + 0.25 * (x2 - x1), x2 - 0.25 * (x2 - x1)
            cy0, cy1 = y1 + 0.25 * (y2 - y1), y2 - 0.25 * (y2 - y1)
            patch = depth[int(cy0 * sy) : max(int(cy1 * sy), int(cy0 * sy) + 1), int(cx0 * sx) : max(int(cx1 * sx), int(cx0 * sx) + 1)]
            errors.append(abs(float(np.median(patch)) - z) / z)
    return float(np.median(errors)), len(errors)


def timings(sessions, x):
    times = {name: [] for name in sessions}
    for name, sess in sessions.items():
        for _ in range(WARM_UP):
            sess.run(None, {sess.get_inputs()[0].name: x})
    for _ in range(ROUNDS):
        for name, sess in sessions.items():
            start = time.perf_counter()
            sess.run(None, {sess.get_inputs()[0].name: x})
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) * 1e3 for name, t in times.items()}


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    models, kitti, out_dir = sys.argv[1:]
    paths = sorted(glob.glob(os.path.join(kitti, "image_2", "*.png")))
    if len(paths) < CALIBRATION_FRAMES:
        sys.exit(f"{kitti}/image_2: {CALIBRATION_FRAMES} frames (*.png) needed, found {len(paths)}")
    fp32 = os.path.join(models, "rtmonodepth_s_dyn.onnx")
    int8 = os.path.join(models, "rtmonodepth_s_dyn_int8.onnx")
    if not os.path.isfile(fp32):
        sys.exit(f"{fp32}: not found")
    os.makedirs(out_dir, exist_ok=True)
    work = os.path.join(out_dir, "variants.tmp")
    os.makedirs(work, exist_ok=True)
    try:
        files = {"fp32": fp32, "half": os.path.join(work, "half.onnx")}
        cut_last_stage(fp32, files["half"])
        if os.path.isfile(int8):
            files["int8"] = int8
            files["int8-half"] = os.path.join(work, "int8_half.onnx")
            cut_last_stage(int8, files["int8-half"])
        for name, source in (("int8-rr", fp32), ("half-int8-rr", files["half"])):
            files[name] = os.path.join(work, name + ".onnx")
            quantize_reduced_range(source, files[name], paths[:CALIBRATION_FRAMES], work)

        frames = []
        for path in paths:
            label = os.path.join(kitti, "label_2", os.path.splitext(os.path.basename(path))[0] + ".txt")
            if os.path.isfile(label):
                x, size = net_input(path)
                frames.append((x, size, labels(label)))
        sessions = {name: session(path) for name, path in files.items()}
        errors = {name: median_error(sess, frames) for name, sess in sessions.items()}
        reference = errors["fp32"][0]
        kept = {name: sess for name, sess in sessions.items() if errors[name][0] <= reference + TOLERANCE}
        ms = timings(kept, net_input(paths[0])[0])
        chosen = min(ms, key=ms.get)
        target = os.path.join(out_dir, "rtmonodepth.onnx")
        shutil.copyfile(files[chosen], target + ".part")
        os.replace(target + ".part", target)
        report = {
            "chosen": chosen,
            "tolerance": TOLERANCE,
            "variants": [
                {
                    "name": name,
                    "median_abs_rel": round(errors[name][0], 4),
                    "objects": errors[name][1],
                    "kept": name in kept,
                    "ms": round(ms[name], 1) if name in ms else None,
                }
                for name in files
            ],
        }
        with open(os.path.join(out_dir, "rtmonodepth.json"), "w") as f:
            json.dump(report, f, indent=2)
        for v in report["variants"]:
            timing = f"{v['ms']:.1f} ms" if v["ms"] is not None else "not timed"
            print(f"  {v['name']:<13} median error {100 * v['median_abs_rel']:.1f} % ({v['objects']} objects), {timing}")
        print(f"wrote {target} ({chosen})")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
