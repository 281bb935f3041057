#!/usr/bin/env bash
# A KITTI tracking sequence folder (video.mp4, label_02/NNNN.txt, calib/NNNN.txt) played
# backward into another folder: what came near now recedes, and cars come into view cut by the
# frame's side, as traffic overtaking the camera does. A drive whose motion the forward one
# lacks, to check settings tuned on it (`darf-cli eval kitti-tracking DST`).
#
# Usage: scripts/reverse_sequence.sh SRC DST   (needs ffmpeg and ffprobe)
set -euo pipefail
if [ $# -ne 2 ]; then
  echo "usage: $0 SRC DST" >&2
  exit 2
fi
src=$1 dst=$2
shopt -s nullglob
labels=("$src"/label_02/*.txt)
if [ ${#labels[@]} -ne 1 ]; then
  echo "$src/label_02: expected one label file, found ${#labels[@]}" >&2
  exit 1
fi
name=$(basename "${labels[0]}")
for f in "$src/video.mp4" "$src/calib/$name"; do
  [ -f "$f" ] || { echo "$f: missing" >&2; exit 1; }
done
frames=$(ffprobe -v error -count_frames -select_streams v:0 -show_entries stream=nb_read_frames -of csv=p=0 "$src/video.mp4")
rate=$(ffprobe -v error -select_streams v:0 -show_entries stream=r_frame_rate -of csv=p=0 "$src/video.mp4")
mkdir -p "$dst/label_02" "$dst/calib"
cp "$src/calib/$name" "$dst/calib/$name"
# The whole clip is held in memory to reverse it: fine for a KITTI sequence (hundreds of frames).
ffmpeg -loglevel error -y -i "$src/video.mp4" -an -vf reverse -c:v libx264 -pix_fmt yuv420p -r "$rate" "$dst/video.mp4"
awk -v n="$frames" 'NF { $1 = n - 1 - $1; print }' "${labels[0]}" | sort -s -n -k1,1 > "$dst/label_02/$name"
echo "$dst: $frames frames at $rate fps, played backward"
