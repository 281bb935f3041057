// The viewer: the camera list, one tile per camera with its live picture, bird's-eye view and
// timings, and uploads. It uses the same HTTP and WebSocket API as any other client.

import { drawPicture, drawBirdsEye, drawTimings } from "./draw.js";

const DEFAULT_HFOV_DEG = 81.4;
const POLL_MS = 1000;
const state = {
  token: localStorage.getItem("darf-token") || "",
  tiles: new Map(), // camera id -> tile
  config: null,
};

const $ = (selector, root = document) => root.querySelector(selector);

function headers(extra = {}) {
  return state.token ? { ...extra, Authorization: `Bearer ${state.token}` } : extra;
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: headers(options.headers) });
  const text = await response.text();
  let body = null;
  try {
    body = text ? JSON.parse(text) : null;
  } catch {
    body = { error: "bad_response", detail: text.slice(0, 200) };
  }
  if (!response.ok) {
    const detail = body && body.detail ? body.detail : response.statusText;
    throw new Error(`${response.status} ${body && body.error ? body.error : ""}: ${detail}`);
  }
  return body;
}

function say(message, isError = false) {
  const line = $("#message");
  line.textContent = message;
  line.classList.toggle("error", isError);
}

// The focal length and principal point for a picture `width` wide, for pictures that do not come
// with the server's own (uploaded images): the configured camera, else the field of view.
function viewFor(width) {
  const camera = state.config && state.config.pipeline && state.config.pipeline.camera;
  // darf-core's default where the configuration could not be read.
  const ttc_warning_s = state.config ? state.config.pipeline.tracker.ttc_warning_s : 3.0;
  if (camera && camera.mode === "given" && camera.fx && camera.cx) {
    return { fx: camera.fx, cx: camera.cx, fx_source: "configured", ttc_warning_s };
  }
  const hfov = camera && camera.hfov_deg ? camera.hfov_deg : DEFAULT_HFOV_DEG;
  return { fx: width / 2 / Math.tan((hfov * Math.PI) / 360), cx: width / 2, fx_source: "field-of-view", ttc_warning_s };
}

function makeTile(key, title, attributes) {
  const tile = $("#tile-template").content.firstElementChild.cloneNode(true);
  for (const [k, v] of Object.entries(attributes)) tile.setAttribute(k, v);
  tile.dataset.frames = "0";
  $(".name", tile).textContent = title;
  $("#tiles").appendChild(tile);
  return tile;
}

// Draws one result into its tile and counts it.
function show(tile, bitmap, result, view) {
  const labels = drawPicture($("canvas.picture", tile), bitmap, result, { showRoi: $("#show-roi").checked, ttcWarningS: view.ttc_warning_s });
  drawBirdsEye($("svg.bev", tile), result, view, view.ttc_warning_s);
  drawTimings($(".timings", tile), result);
  const canvas = $("canvas.picture", tile);
  canvas.dataset.labels = JSON.stringify(labels.map((l) => [l.rect.x1, l.rect.y1, l.rect.x2, l.rect.y2]));
  canvas.dataset.boxes = JSON.stringify(result.detections.map((d) => [...d.bbox, d.class_id, d.ttc_s != null && d.ttc_s < view.ttc_warning_s ? 1 : 0]));
  $(".objects", tile).textContent = `${result.detections.length} objects · frame ${result.frame} · fx ${view.fx.toFixed(0)} px (${view.fx_source})`;
  tile.last = { bitmap, result, view };
  tile.dataset.frames = String(Number(tile.dataset.frames) + 1);
  tile.dataset.objects = String(result.detections.filter((d) => d.distance_m != null).length);
}

// A camera's tile: its live feed over a WebSocket, reopened while the camera exists.
class CameraTile {
  constructor(id) {
    this.id = id;
    this.element = makeTile(id, id, { "data-camera": id });
    $(".remove", this.element).addEventListener("click", () => this.remove());
    this.pending = null;
    this.drawing = false;
    this.closed = false;
    this.open();
  }

  open() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const token = state.token ? `&access_token=${encodeURIComponent(state.token)}` : "";
    const socket = new WebSocket(`${scheme}://${location.host}/v1/cameras/${encodeURIComponent(this.id)}/live?fps=10${token}`);
    socket.binaryType = "blob";
    socket.onmessage = (event) => this.receive(event.data);
    socket.onclose = () => {
      if (!this.closed) setTimeout(() => !this.closed && this.open(), 1000);
    };
    this.socket = socket;
  }

  receive(data) {
    if (typeof data === "string") {
      const message = JSON.parse(data);
      if (message.type === "frame") this.pending = message;
      return;
    }
    const message = this.pending;
    this.pending = null;
    // A picture that comes while the last is still being drawn is skipped.
    if (!message || this.drawing) return;
    this.drawing = true;
    createImageBitmap(data)
      .then((bitmap) => show(this.element, bitmap, message.frame.result, message.view))
      .catch((e) => say(`camera ${this.id}: cannot draw a frame: ${e.message}`, true))
      .finally(() => (this.drawing = false));
  }

  update(status) {
    const badge = $(".state", this.element);
    badge.textContent = status.state;
    badge.className = `state state-${status.state}`;
    this.element.dataset.state = status.state;
    $(".rate", this.element).textContent = `${status.fps.toFixed(1)} frames/s · ${status.frames} frames · ${status.dropped} dropped · ${status.errors} errors`;
    $(".error", this.element).textContent = status.last_error && status.state !== "running" ? status.last_error : "";
  }

  async remove() {
    try {
      await api(`/v1/cameras/${encodeURIComponent(this.id)}`, { method: "DELETE" });
      this.close();
      await refresh();
    } catch (e) {
      say(`cannot remove camera ${this.id}: ${e.message}`, true);
    }
  }

  close() {
    this.closed = true;
    if (this.socket) this.socket.close();
    this.element.remove();
    state.tiles.delete(this.id);
  }
}

function listItem(status) {
  const item = document.createElement("li");
  item.dataset.cameraItem = status.id;
  const name = document.createElement("span");
  name.className = "name";
  name.textContent = status.id;
  const badge = document.createElement("span");
  badge.className = `state state-${status.state}`;
  badge.textContent = status.state;
  const rate = document.createElement("span");
  rate.className = "rate";
  rate.textContent = `${status.fps.toFixed(1)}/s`;
  const uri = document.createElement("span");
  uri.className = "uri";
  uri.textContent = status.uri;
  uri.title = status.last_error || status.uri;
  item.append(name, badge, rate, uri);
  // In a cluster (`--nats`) every node lists every camera, with the node that runs it.
  if (status.node) {
    const node = document.createElement("span");
    node.className = "node";
    node.textContent = `on ${status.node}`;
    item.dataset.node = status.node;
    item.append(node);
  }
  return item;
}

async function refresh() {
  let cameras;
  try {
    cameras = await api("/v1/cameras");
  } catch (e) {
    $("#server").textContent = `server: ${e.message}`;
    $("#server").className = "down";
    return;
  }
  $("#server").textContent = `server: ${cameras.length} camera${cameras.length === 1 ? "" : "s"}`;
  $("#server").className = "up";
  $("#camera-list").replaceChildren(...cameras.map(listItem));
  const seen = new Set();
  for (const status of cameras) {
    // Another node's camera has its picture there: it is listed, not shown.
    if (status.state === "remote" || status.state === "unowned") continue;
    seen.add(status.id);
    if (!state.tiles.has(status.id)) state.tiles.set(status.id, new CameraTile(status.id));
    state.tiles.get(status.id).update(status);
  }
  for (const [id, tile] of state.tiles) if (!seen.has(id)) tile.close();
  $("#empty").hidden = document.querySelectorAll("#tiles .tile").length > 0;
}

async function addCamera(event) {
  event.preventDefault();
  const form = event.target;
  const spec = { id: form.elements.id.value.trim(), uri: form.elements.uri.value.trim(), loop: form.elements.loop.checked };
  try {
    await api("/v1/cameras", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(spec) });
    form.reset();
    say(`camera ${spec.id} added`);
    await refresh();
  } catch (e) {
    say(`cannot add camera ${spec.id}: ${e.message}`, true);
  }
}

let uploads = 0;

// An image goes to /v1/detect and is shown in a tile of its own; a video becomes a camera.
async function upload(event) {
  const file = event.target.files[0];
  if (!file) return;
  event.target.value = "";
  try {
    if (file.type.startsWith("image/")) {
      say(`${file.name}: detecting…`);
      const result = await api("/v1/detect", { method: "POST", headers: { "Content-Type": file.type }, body: file });
      const bitmap = await createImageBitmap(file);
      uploads += 1;
      const tile = makeTile(`image-${uploads}`, file.name, { "data-upload": file.name });
      $(".state", tile).textContent = "image";
      $(".remove", tile).addEventListener("click", () => tile.remove());
      show(tile, bitmap, result, viewFor(result.width));
      say(`${file.name}: ${result.detections.length} objects`);
    } else {
      say(`${file.name}: uploading…`);
      const loop = $("#upload-loop").checked ? "?loop" : "";
      const camera = await api(`/v1/uploads${loop}`, { method: "POST", headers: { "Content-Type": file.type || "application/octet-stream" }, body: file });
      say(`${file.name}: playing as camera ${camera.id}`);
      await refresh();
    }
  } catch (e) {
    say(`${file.name}: ${e.message}`, true);
  }
}

function redraw() {
  for (const tile of document.querySelectorAll(".tile")) {
    if (tile.last) {
      const { bitmap, result, view } = tile.last;
      drawPicture($("canvas.picture", tile), bitmap, result, { showRoi: $("#show-roi").checked, ttcWarningS: view.ttc_warning_s });
    }
  }
}

async function start() {
  $("#token").value = state.token;
  $("#token").addEventListener("change", (event) => {
    state.token = event.target.value.trim();
    localStorage.setItem("darf-token", state.token);
    for (const tile of state.tiles.values()) tile.close();
    refresh();
  });
  $("#token-form").addEventListener("submit", (event) => event.preventDefault());
  $("#add-camera").addEventListener("submit", addCamera);
  $("#upload-file").addEventListener("change", upload);
  $("#show-roi").addEventListener("change", redraw);
  try {
    state.config = await api("/v1/config");
  } catch (e) {
    say(`cannot read the configuration: ${e.message}`, true);
  }
  await refresh();
  setInterval(refresh, POLL_MS);
}

start();
