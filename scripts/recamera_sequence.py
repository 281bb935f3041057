#!/usr/bin/env python3
"""A KITTI tracking sequence folder (video.mp4, label_02/NNNN.txt, calib/NNNN.txt) as if shot
through a longer lens: a centred window of FRAC of each frame is cut out and scaled back to the
full size, so the focal length in pixels grows by 1/FRAC. Boxes and P2 follow, Z stays; an
object whose box leaves the window by more than 10 % becomes DontCare. A camera the forward
drive was not shot with, to check settings tuned on it (`darf-cli eval kitti-tracking DST`).

Usage: scripts/recamera_sequence.py SRC DST FRAC   (needs ffmpeg; FRAC in (0, 1])"""
import os
import subprocess
import sys

# KITTI's label rows: the shared MP4 may carry padding rows below the picture (4:2:0).
LABEL_ROWS = 375


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, dst, frac = sys.argv[1], sys.argv[2], float(sys.argv[3])
    if not 0.0 < frac <= 1.0:
        sys.exit(f"FRAC must be in (0, 1], got {frac}")
    labels = [f for f in os.listdir(f"{src}/label_02") if f.endswith(".txt")]
    if len(labels) != 1:
        sys.exit(f"{src}/label_02: expected one label file, found {len(labels)}")
    name = labels[0]
    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height", "-of", "csv=p=0", f"{src}/video.mp4"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()
    width, height = map(int, probe.split(","))
    rows = min(height, LABEL_ROWS)
    cw, ch = round(width * frac), round(rows * frac)
    x0, y0 = round((width - cw) / 2), round((rows - ch) / 2)
    sx, sy = width / cw, rows / ch
    os.makedirs(f"{dst}/label_02", exist_ok=True)
    os.makedirs(f"{dst}/calib", exist_ok=True)
    subprocess.run(
        ["ffmpeg", "-loglevel", "error", "-y", "-i", f"{src}/video.mp4", "-an",
         "-vf", f"crop={cw}:{ch}:{x0}:{y0},scale={width}:{rows}:flags=bicubic,pad={width}:{height}:0:0",
         "-c:v", "libx264", "-pix_fmt", "yuv420p", f"{dst}/video.mp4"],
        check=True,
    )
    out = []
    for line in open(f"{src}/label_02/{name}"):
        f = line.split()
        if not f:
            continue
        x1, y1, x2, y2 = map(float, f[6:10])
        nx1, ny1, nx2, ny2 = (x1 - x0) * sx, (y1 - y0) * sy, (x2 - x0) * sx, (y2 - y0) * sy
        cx1, cy1, cx2, cy2 = max(nx1, 0), max(ny1, 0), min(nx2, width - 1), min(ny2, rows - 1)
        area = max(nx2 - nx1, 1e-6) * max(ny2 - ny1, 1e-6)
        visible = max(cx2 - cx1, 0) * max(cy2 - cy1, 0) / area
        if visible <= 0:
            continue
        if visible < 0.9 and f[2] != "DontCare":
            f[1], f[2] = "-1", "DontCare"
        f[6:10] = [f"{v:.2f}" for v in (cx1, cy1, cx2, cy2)]
        out.append(" ".join(f))
    with open(f"{dst}/label_02/{name}", "w") as w:
        w.write("\n".join(out) + "\n")
    calib = []
    for line in open(f"{src}/calib/{name}"):
        if line.startswith("P2:"):
            v = list(map(float, line.split()[1:]))
            r0, r1, r2 = v[0:4], v[4:8], v[8:12]
            # P2 = K [R|t]: rows 0 and 1 scale and shift with the window; row 2 stays.
            r0 = [sx * (a - x0 * c) for a, c in zip(r0, r2)]
            r1 = [sy * (a - y0 * c) for a, c in zip(r1, r2)]
            line = "P2: " + " ".join(f"{x:.12e}" for x in r0 + r1 + r2) + "\n"
        calib.append(line)
    with open(f"{dst}/calib/{name}", "w") as w:
        w.write("".join(calib))
    print(f"{dst}: focal length x{1 / frac:.3f}, window {cw}x{ch} at ({x0}, {y0})")


if __name__ == "__main__":
    main()
