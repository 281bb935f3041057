// Drawing one frame's result: boxes and labels on the picture, the near region, the bird's-eye
// view and the stage timings. Colours and label rules follow darf-core's annotated output.

// d3's category10, indexed by class id, as darf-core's annotation uses it.
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
export const WARNING = "#ff0000";
export const ROI = "#00ffff";
const SVG = "http://www.w3.org/2000/svg";

export function isWarning(det, ttcWarningS) {
  return det.ttc_s != null && det.ttc_s < ttcWarningS;
}

export function colour(det, ttcWarningS) {
  return isWarning(det, ttcWarningS) ? WARNING : PALETTE[det.class_id % PALETTE.length];
}

// A label, then shorter forms of it for crowded places.
function labelVariants(det) {
  const distance = det.distance_m == null ? "?" : `${det.distance_m.toFixed(1)} m`;
  const confidence = det.predicted ? "pred" : det.confidence.toFixed(2);
  const id = det.track_id == null ? "" : `#${det.track_id} `;
  const ttc = det.ttc_s == null ? "" : ` TTC ${det.ttc_s.toFixed(1)} s`;
  const variants = [`${id}${det.class} ${confidence} ${distance}${ttc}`, `${id}${det.class} ${distance}${ttc}`, `${id}${distance}${ttc}`, distance];
  return variants.filter((v, i) => variants.indexOf(v) === i);
}

function intersects(a, b) {
  return a.x1 < b.x2 && b.x1 < a.x2 && a.y1 < b.y2 && b.y1 < a.y2;
}

// Where each label goes so that none covers another: warnings first, then the nearest; each
// takes the first free place above, below, inside or beside its box, shortened where crowded,
// then rows further away (with a leader line); a label with no free place is left out.
export function placeLabels(ctx, detections, width, height, ttcWarningS, fontPx) {
  const order = detections.map((_, i) => i);
  const near = (d) => (d.distance_m == null ? Infinity : d.distance_m);
  order.sort((a, b) => {
    const [da, db] = [detections[a], detections[b]];
    return Number(isWarning(db, ttcWarningS)) - Number(isWarning(da, ttcWarningS)) || near(da) - near(db);
  });
  const placed = [];
  const pad = 3;
  for (const i of order) {
    const det = detections[i];
    const [bx1, by1, bx2, by2] = det.bbox;
    let done = false;
    for (const px of [fontPx, Math.max(9, Math.round(fontPx * 0.7))]) {
      ctx.font = `${px}px system-ui, sans-serif`;
      const th = px + 2 * pad;
      for (let row = 0; row <= 3 && !done; row++) {
        for (const text of labelVariants(det)) {
          const tw = ctx.measureText(text).width + 2 * pad;
          if (tw > width || th > height) continue;
          const step = row * th;
          const candidates = row === 0
            ? [[bx1, by1 - th], [bx1, by2], [bx1, by1], [bx2 - tw, by1 - th], [bx2 - tw, by2], [bx2, by1], [bx1 - tw, by1]]
            : [[bx1, by1 - th - step], [bx1, by2 + step], [bx2 - tw, by1 - th - step], [bx2 - tw, by2 + step]];
          for (const [cx, cy] of candidates) {
            const x = Math.min(Math.max(cx, 0), width - tw);
            const y = Math.min(Math.max(cy, 0), height - th);
            const rect = { x1: x, y1: y, x2: x + tw, y2: y + th };
            if (placed.every((p) => !intersects(p.rect, rect))) {
              placed.push({ detection: i, text, rect, fontPx: px, leader: row > 0 });
              done = true;
              break;
            }
          }
          if (done) break;
        }
      }
      if (done) break;
    }
  }
  return placed;
}

// The picture with the near region, the boxes and their labels; returns the labels placed.
export function drawPicture(canvas, bitmap, result, { showRoi, ttcWarningS }) {
  if (canvas.width !== result.width || canvas.height !== result.height) {
    canvas.width = result.width;
    canvas.height = result.height;
  }
  const ctx = canvas.getContext("2d");
  ctx.drawImage(bitmap, 0, 0, result.width, result.height);
  const line = Math.max(2, Math.round(result.height / 180));
  if (showRoi) {
    ctx.save();
    ctx.fillStyle = "rgba(0, 255, 255, 0.12)";
    ctx.strokeStyle = ROI;
    ctx.lineWidth = 1;
    ctx.setLineDash([6, 4]);
    for (const [x1, y1, x2, y2] of result.roi.boxes) {
      ctx.fillRect(x1, y1, x2 - x1, y2 - y1);
      ctx.strokeRect(x1 + 0.5, y1 + 0.5, x2 - x1 - 1, y2 - y1 - 1);
    }
    ctx.restore();
  }
  for (const det of result.detections) {
    const [x1, y1, x2, y2] = det.bbox;
    ctx.save();
    ctx.strokeStyle = colour(det, ttcWarningS);
    ctx.lineWidth = isWarning(det, ttcWarningS) ? 2 * line : det.predicted ? Math.max(1, line / 2) : line;
    if (det.predicted) ctx.setLineDash([8, 5]);
    ctx.strokeRect(x1, y1, x2 - x1, y2 - y1);
    ctx.restore();
  }
  // Readable once the browser scales a wide frame down to its tile.
  const fontPx = Math.max(12, Math.round(Math.max(result.height / 26, result.width / 70)));
  const labels = placeLabels(ctx, result.detections, result.width, result.height, ttcWarningS, fontPx);
  ctx.textBaseline = "top";
  for (const label of labels) {
    const det = result.detections[label.detection];
    const { x1, y1, x2, y2 } = label.rect;
    const fill = colour(det, ttcWarningS);
    if (label.leader) {
      const [bx1, by1, , by2] = det.bbox;
      ctx.strokeStyle = fill;
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.moveTo(x1 + 4, y1 < by1 ? y2 : y1);
      ctx.lineTo(bx1 + 4, y1 < by1 ? by1 : by2);
      ctx.stroke();
    }
    ctx.fillStyle = fill;
    ctx.fillRect(x1, y1, x2 - x1, y2 - y1);
    ctx.fillStyle = "#ffffff";
    ctx.font = `${label.fontPx}px system-ui, sans-serif`;
    ctx.fillText(label.text, x1 + 3, y1 + 3);
  }
  return labels;
}

function svg(name, attributes, parent) {
  const element = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attributes)) element.setAttribute(k, v);
  if (parent) parent.appendChild(element);
  return element;
}

// Lateral offset (right positive) and distance ahead of each ranged object, metres: the box's
// centre column through the pinhole at the object's distance.
export function groundPositions(result, view) {
  return result.detections
    .map((det, i) => ({ det, i }))
    .filter(({ det }) => det.distance_m != null)
    .map(({ det, i }) => {
      const u = (det.bbox[0] + det.bbox[2]) / 2;
      return { det, i, ahead: det.distance_m, lateral: (det.distance_m * (u - view.cx)) / view.fx };
    });
}

// The bird's-eye view: the camera at the bottom, its field of view, range rings every 10 m, and
// one mark per ranged object at its lateral offset and distance.
export function drawBirdsEye(element, result, view, ttcWarningS) {
  const objects = groundPositions(result, view);
  const farthest = Math.max(0, ...objects.map((o) => o.ahead));
  const range = Math.min(100, Math.max(30, Math.ceil((farthest + 5) / 10) * 10));
  const half = range * 0.75;
  element.replaceChildren();
  element.setAttribute("viewBox", `${-half} ${-range} ${2 * half} ${range + 2}`);
  svg("rect", { x: -half, y: -range, width: 2 * half, height: range + 2, class: "ground" }, element);
  for (let r = 10; r <= range; r += 10) {
    svg("circle", { cx: 0, cy: 0, r, class: "ring" }, element);
    const label = svg("text", { x: 0.6, y: -r + 2.2, class: "ring-label", "font-size": range / 22 }, element);
    label.textContent = `${r} m`;
  }
  const edge = Math.atan2(view.cx, view.fx);
  for (const side of [-1, 1]) {
    svg("line", { x1: 0, y1: 0, x2: side * range * Math.sin(edge) * 1.5, y2: -range * Math.cos(edge) * 1.5, class: "fov" }, element);
  }
  svg("path", { d: `M0 0 l${-range / 40} ${range / 25} h${range / 20} z`, class: "ego" }, element);
  for (const { det, ahead, lateral } of objects) {
    const mark = svg("g", { class: "object", "data-class": det.class }, element);
    if (det.track_id != null) mark.setAttribute("data-track", String(det.track_id));
    const fill = colour(det, ttcWarningS);
    svg("circle", { cx: lateral, cy: -ahead, r: range / 60, fill, stroke: isWarning(det, ttcWarningS) ? "#ffffff" : "none" }, mark);
    const text = svg("text", { x: lateral + range / 45, y: -ahead + range / 80, "font-size": range / 24, class: "object-label" }, mark);
    text.textContent = `${det.track_id == null ? "" : "#" + det.track_id + " "}${ahead.toFixed(1)} m`;
  }
}

const STAGES = ["depth", "darf", "detect", "ranging"];

// One bar per stage, scaled to the frame's total.
export function drawTimings(element, result) {
  const timings = result.timings_ms;
  const total = Math.max(timings.total, 1e-3);
  element.replaceChildren();
  for (const stage of [...STAGES, "total"]) {
    const row = document.createElement("div");
    row.className = `timing timing-${stage}`;
    const name = document.createElement("span");
    name.className = "stage";
    name.textContent = stage;
    const bar = document.createElement("span");
    bar.className = "bar";
    const fill = document.createElement("span");
    fill.className = "fill";
    fill.style.width = `${Math.min(100, (100 * timings[stage]) / total).toFixed(1)}%`;
    bar.appendChild(fill);
    const ms = document.createElement("span");
    ms.className = "ms";
    ms.textContent = `${timings[stage].toFixed(1)} ms`;
    row.append(name, bar, ms);
    element.appendChild(row);
  }
  const ran = document.createElement("div");
  ran.className = "ran";
  const r = result.ran || {};
  ran.textContent = `depth ${r.depth ? "ran" : "skipped"} · detector: ${r.detect ?? "roi"} · ROI ${(100 * result.roi.fraction).toFixed(0)} % of the frame`;
  element.appendChild(ran);
}
