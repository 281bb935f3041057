openapi: 3.1.0
info:
  title: darf-server
  version: 0.1.0
  description: |
    Depth-aware object detection and ranging (DARF) as a service. Each frame goes through the
    depth network, the Depth-Aware ROI Filter and the detector; each object comes back with its
    class and distance in metres.

    Every `/v1` route requires `Authorization: Bearer <token>` when the server was started with
    `--token` or `DARF_TOKEN`. `/healthz`, `/readyz` and `/metrics` never do.

    Errors are JSON `{"error": <code>, "detail": <sentence>}`. A refused request that carried a
    body is answered with `Connection: close`.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
  parameters:
    no_darf:
      name: no_darf
      in: query
      description: Skip DARF and run the detector on the whole frame. A bare `?no_darf` means true; `false` or `0` runs DARF.
      schema: { type: string, enum: ["", "true", "1", "yes", "false", "0", "no"] }
    conf:
      name: conf
      in: query
      description: Minimum detection confidence for this request (default from the configuration).
      schema: { type: number, minimum: 0, maximum: 1 }
  schemas:
    Error:
      type: object
      required: [error, detail]
      additionalProperties: false
      properties:
        error:
          type: string
          description: Stable code (`bad_message` and `bad_timestamp` only on a stream; `bad_timestamp` is a frame whose `timestamp_ms` does not come after the previous frame's).
          enum: [bad_request, bad_image, image_too_large, payload_too_large, unsupported_media_type, unauthorized,
                 timeout, busy, shutting_down, not_ready, not_found, method_not_allowed, not_websocket, internal, bad_message, bad_timestamp, conflict]
        detail: { type: string, description: What was wrong, in words. }
    CameraSpec:
      type: object
      required: [id]
      additionalProperties: false
      properties:
        id: { type: string, pattern: "^[A-Za-z0-9_-]{1,64}$" }
        uri: { type: string, description: "A video file's path on the server, or an rtsp://, http:// or https:// URL; required unless push." }
        push:
          type: boolean
          default: false
          description: "In a cluster (--nats): the camera's frames are pushed to NATS on darf.v1.frames.<id> (JPEG or PNG, header Darf-Timestamp-Ms), each processed once its owner reads it and acknowledged once its result is stored; no uri. A single node refuses it (400)."
        camera:
          type: object
          description: "The camera's own calibration, the [camera] section's fields with mode given (fx, fy, cx, cy required; height_m, pitch_deg, roll_deg): used for its frames in place of the server's, and stored with it in a cluster. One that cannot be resolved gets 400."
        loop: { type: boolean, default: false, description: A file starts over when it ends. }
        jsonl: { type: string, description: "Also write each result as a JSON line to this file on the server (400 at registration when it cannot be created)." }
        mcap: { type: string, description: "Also record each frame and result to this Foxglove MCAP file on the server; complete once the camera is removed or finished." }
    CameraStatus:
      type: object
      required: [id, loop, state, frames, errors, dropped, fps, reconnects]
      properties:
        id: { type: string }
        uri: { type: string, description: Absent for a pushed camera. }
        push: { type: boolean }
        camera: { type: object, description: "The camera's own calibration, where it has one." }
        loop: { type: boolean }
        state:
          enum: [starting, running, reconnecting, finished, failed, remote, unowned]
          description: "reconnecting: the source broke off or cannot be opened now and is retried with backoff (0.5 s doubling to 10 s); finished: a file, not looped, played to its end; failed: not a video FFmpeg can read, not retried; in a cluster (--nats): remote, another node (node) owns and runs it; unowned, no node has claimed it yet."
        last_error: { type: string }
        frames: { type: integer, description: Frames with a result. }
        errors: { type: integer, description: Frames that could not be decoded or processed. }
        dropped: { type: integer, description: Frames a newer one replaced while they waited for a worker (the camera never builds a backlog). }
        fps: { type: number, description: Results per second over the last 3 s. }
        reconnects: { type: integer }
        timings_ms: { type: object, description: The latest result's stage timings. }
        node: { type: string, description: "In a cluster (--nats): the node that owns the camera." }
    FrameResult:
      description: One frame's result; the full schema is `schema/frame.schema.json` ($defs/result) in the repository.
      type: object
      required: [frame, source, width, height, roi, detections, ranging, ran, timings_ms]
      properties:
        frame: { type: integer, minimum: 0, description: "HTTP: the server's request counter; stream: the frame's 0-based position in the stream." }
        source: { type: string, description: "`http`, or `stream-<n>` for stream n." }
        timestamp_ms: { type: number, description: "Stream only: the frame's `timestamp_ms` as the client sent it, the time the tracker used. Absent when the client sent none, and for HTTP frames." }
        width: { type: integer }
        height: { type: integer }
        roi:
          type: object
          properties:
            boxes: { type: array, items: { type: array, items: { type: number }, minItems: 4, maxItems: 4 } }
            fraction: { type: number }
        detections:
          type: array
          items:
            type: object
            required: [class_id, class, confidence, bbox, relative_depth, distance_m, distance_raw_m, track_id, closing_speed_mps, ttc_s, ttc_source, predicted]
            properties:
              class_id: { type: integer }
              class: { type: string }
              confidence: { type: number }
              bbox: { type: array, items: { type: number }, minItems: 4, maxItems: 4, description: "[x1, y1, x2, y2] in frame pixels" }
              relative_depth: { type: [number, "null"], description: "Null on stream frames without depth." }
              distance_m: { type: [number, "null"], description: "Metres from the camera, smoothed along the track when tracked (else the frame's own, `distance_raw_m`)." }
              distance_raw_m: { type: [number, "null"], description: "This frame's own distance, before smoothing: from the depth map, or on a stream frame without depth the one the track's box scale carries; null for predicted boxes." }
              distance_sigma_m: { type: number, minimum: 0, description: "One sigma of `distance_raw_m`, m, from the ranging method's error measured at that distance; absent for relative-depth methods and on frames without depth." }
              track_id: { type: [integer, "null"], minimum: 1, description: "Stream only: from 1 in each stream, stable for the object's life and never reused within the stream; null until the track is confirmed, with --no-track, and always for /v1/detect." }
              closing_speed_mps: { type: [number, "null"], description: "Speed towards the camera, m/s, positive when approaching; null when not tracked, and while the track has fewer than two distances (or has had none for tracker.max_age_s)." }
              ttc_s: { type: [number, "null"], description: "Time to collision, s, only while closing (and never beside a closing_speed_mps under tracker.min_closing_speed_mps); null otherwise." }
              ttc_source: { enum: [range, scale, fused, null], description: "What ttc_s came from: the range filter, the box's growth, or both." }
              predicted: { type: boolean, description: "Stream only, true: not detected on this frame but predicted by its track, as the detector did not look there (a far, slow object between keyframes); box, distance, speed and TTC are the track's prediction." }
        ranging:
          type: object
          properties:
            method: { enum: [thesis, depth-metric] }
            model: { type: [string, "null"] }
        ran:
          type: object
          description: "What ran on this frame: HTTP frames get depth and the DARF region; stream frames follow the stream's schedule (`[schedule]`)."
          required: [depth, detect]
          properties:
            depth: { type: boolean, description: "The depth net ran on this frame; otherwise distances come from the tracks." }
            depth_frame: { type: integer, minimum: 0, description: "The earlier frame whose picture the map is of, where depth runs beside the frames (`schedule.depth_async`, darf-cli's `--depth-async`); absent when it is this frame's own, as on every frame the server processes." }
            detect: { enum: [full, roi, none], description: "Where the detector looked: the whole frame, crops, or nowhere." }
        timings_ms:
          type: object
          properties:
            depth: { type: number }
            darf: { type: number }
            detect: { type: number }
            ranging: { type: number }
            total: { type: number }
    StreamMeta:
      description: Optional text message sent before a binary frame message.
      type: object
      additionalProperties: false
      properties:
        id: { type: [string, number], description: Echoed in the frame's reply; default the frame's 0-based position in the stream. }
        timestamp_ms: { type: number, description: "The frame's time, ms (any origin, increasing along the stream). Echoed unchanged in the frame's reply, copied into `result.timestamp_ms`, and the tracker's clock; without it the tracker uses the time the server received the frame." }
    StreamMessage:
      description: A message the server sends on `/v1/stream`.
      oneOf:
        - type: object
          description: A frame's result; one per frame, in the order the frames were sent.
          required: [type, id, timestamp_ms, result]
          properties:
            type: { const: result }
            id: { type: [string, number] }
            timestamp_ms: { type: [number, "null"] }
            result: { $ref: "#/components/schemas/FrameResult" }
        - type: object
          description: A frame that could not be processed (it takes that frame's place), or, with `id` null, a text message that was not a StreamMeta. The stream stays open.
          required: [type, id, timestamp_ms, error, detail]
          properties:
            type: { const: error }
            id: { type: [string, number, "null"] }
            timestamp_ms: { type: [number, "null"] }
            error: { type: string }
            detail: { type: string }
        - type: object
          description: Frames accepted but never processed. `queue_full` (real-time mode, sent before the next reply) or `closing` (the stream closed with frames still waiting).
          required: [type, ids, reason]
          properties:
            type: { const: dropped }
            ids: { type: array, items: { type: [string, number] } }
            reason: { enum: [queue_full, closing] }
paths:
  /v1/detect:
    post:
      summary: Detect and range the objects in one frame.
      description: "A single frame is not tracked: `track_id`, `closing_speed_mps`, `ttc_s` and `ttc_source` are null and `distance_m` equals `distance_raw_m`."
      security: [{ bearer: [] }, {}]
      parameters:
        - $ref: "#/components/parameters/no_darf"
        - $ref: "#/components/parameters/conf"
      requestBody:
        required: true
        description: The encoded frame (at most `--max-body-bytes`, at most `--max-pixels` pixels).
        content:
          image/jpeg: { schema: { type: string, format: binary } }
          image/png: { schema: { type: string, format: binary } }
      responses:
        "200":
          description: The frame's result.
          content: { application/json: { schema: { $ref: "#/components/schemas/FrameResult" } } }
        "400":
          description: "`bad_image` (garbage, empty, truncated, 0×0), `image_too_large` (over --max-pixels), `bad_request` (empty body, bad query)."
          content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } }
        "401": { description: Token missing or wrong., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "408": { description: The body did not arrive within --io-timeout., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "413": { description: Body over --max-body-bytes., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "415": { description: Content-Type missing or not image/jpeg or image/png., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "500": { description: The pipeline failed on a valid image., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "503": { description: "`busy` (--http-queue frames already waiting) or `shutting_down`.", content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/stream:
    get:
      summary: A camera stream over WebSocket.
      description: |
        Upgrade to WebSocket. Send each frame as a binary message (JPEG or PNG), optionally
        preceded by a text StreamMeta message. The server answers each frame with one
        StreamMessage (`result` or `error`), in order, never twice. At most one frame is at a
        worker and `--stream-queue` wait. When the queue is full, `mode=realtime` (default) drops
        the oldest waiting frame and reports it in a `dropped` message; `mode=lossless` stops
        reading until there is room, so TCP slows the client. A client that sends a close frame
        still gets the replies to what it sent, then a close frame (1000). On server shutdown the
        server stops reading, answers the frames it accepted, and closes with 1001. A message or
        frame header over --max-body-bytes closes with 1009, a protocol violation (an unmasked
        frame, a reserved opcode or RSV bit) with 1002, a text message that is not UTF-8 with
        1007, and a stream without a message for --stream-idle-timeout with 1001; a client that
        does not read a reply within --io-timeout loses the stream.

        Each stream has its own schedule (`[schedule]` in the configuration, `--schedule`): by
        default the depth net and the full-frame detector run every 800 ms of stream time, and in
        between the detector looks only at crops around near and closing tracks, while far, slow
        tracks are reported from their prediction (`predicted: true`); `result.ran` says what ran.
        `--schedule every-frame` runs depth and DARF on every frame. Each stream has its own
        tracker (unless the server runs with `--no-track`, which also means every frame gets
        depth), applied to the results in order: detections get a `track_id` (from 1 in each stream, never reused
        within it), the smoothed `distance_m`, `closing_speed_mps` and `ttc_s`. Its clock is the
        client's `timestamp_ms` for each frame, or else the time the server received the frame
        since the stream opened; the first frame decides which, and a later frame with the other
        clock gets a `bad_timestamp` error in its turn. Frames dropped in
        real-time mode never reach the tracker (the next step is longer), and a frame answered
        with an error leaves it unchanged. A track unmatched for longer than `tracker.max_age_s`
        of stream time (1 s by default) ends.
      security: [{ bearer: [] }, {}]
      parameters:
        - $ref: "#/components/parameters/no_darf"
        - $ref: "#/components/parameters/conf"
        - name: mode
          in: query
          schema: { type: string, enum: [realtime, lossless], default: realtime }
      responses:
        "101": { description: Switching to WebSocket; messages are StreamMeta (client) and StreamMessage (server). }
        "400": { description: Bad query, or not a WebSocket request., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "401": { description: Token missing or wrong., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "503": { description: Shutting down., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/config:
    get:
      summary: The configuration in effect.
      security: [{ bearer: [] }, {}]
      responses:
        "200":
          description: "`pipeline`: the darf-core configuration (the TOML sections as JSON); `server`: workers, limits, queue sizes, io_timeout (seconds). The token is never shown."
          content:
            application/json:
              schema:
                type: object
                required: [pipeline, server]
                properties:
                  pipeline: { type: object }
                  server:
                    type: object
                    properties:
                      workers: { type: integer }
                      max_body_bytes: { type: integer }
                      max_pixels: { type: integer }
                      max_decode_bytes: { type: integer }
                      http_queue: { type: integer }
                      stream_queue: { type: integer }
                      io_timeout: { type: number }
                      max_connections: { type: integer }
                      header_timeout: { type: number }
                      stream_idle_timeout: { type: number }
        "401": { description: Token missing or wrong., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/cameras:
    post:
      summary: Registers a camera the server pulls and starts reading it.
      description: The server decodes the source on its own thread, a file at its frame rate, and feeds the same workers as the streams, with a schedule and tracker per camera.
      security: [{ bearer: [] }, {}]
      requestBody: { required: true, content: { application/json: { schema: { $ref: "#/components/schemas/CameraSpec" } } } }
      responses:
        "201": { description: Registered; its first status., content: { application/json: { schema: { $ref: "#/components/schemas/CameraStatus" } } } }
        "400": { description: A bad id, uri scheme or body., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "409": { description: The id is taken (`conflict`)., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
    get:
      summary: Every camera's status.
      security: [{ bearer: [] }, {}]
      responses:
        "200": { description: The cameras., content: { application/json: { schema: { type: array, items: { $ref: "#/components/schemas/CameraStatus" } } } } }
  /v1/cameras/{id}:
    parameters: [{ name: id, in: path, required: true, schema: { type: string } }]
    get:
      summary: One camera's status.
      security: [{ bearer: [] }, {}]
      responses:
        "200": { description: Its status., content: { application/json: { schema: { $ref: "#/components/schemas/CameraStatus" } } } }
        "404": { description: No such camera., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
    delete:
      summary: Stops the camera and frees what it held.
      security: [{ bearer: [] }, {}]
      responses:
        "204": { description: Removed. }
        "404": { description: No such camera., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/cameras/{id}/results:
    parameters: [{ name: id, in: path, required: true, schema: { type: string } }]
    get:
      summary: "The camera's results as they come (WebSocket): one text message per frame, `{\"type\": \"result\", \"camera_id\", \"result\": FrameResult}` or `{\"type\": \"error\", \"camera_id\", \"frame\", \"error\", \"detail\"}`; a subscriber that falls 16 results behind gets `{\"type\": \"missed\", \"results\": n}` instead of holding the camera up."
      security: [{ bearer: [] }, {}]
      responses:
        "101": { description: Switching to WebSocket. }
        "404": { description: No such camera., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/cameras/{id}/live:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
      - { name: fps, in: query, required: false, description: "Most frames a second to send, in (0, 30]; default 10.", schema: { type: number } }
      - { name: access_token, in: query, required: false, description: "The bearer token, for browsers (they cannot set headers on a WebSocket).", schema: { type: string } }
    get:
      summary: "The viewer's feed (WebSocket): per frame shown, a text message `{\"type\": \"frame\", \"view\": {fx, cx, fx_source, ttc_warning_s, hfov_deg?}, \"frame\": {\"type\": \"result\", \"camera_id\", \"result\": FrameResult}}`, then a binary message with the picture as JPEG."
      description: Each viewer gets at most `fps` frames a second, always the newest, so a slow browser skips frames and never holds the camera up. `view` gives the focal length and principal point (the camera's own calibration, the configured camera, or the assumed field of view) that place objects on the ground.
      security: [{ bearer: [] }, {}]
      responses:
        "101": { description: Switching to WebSocket. }
        "400": { description: A bad `fps`., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "404": { description: No such camera., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /v1/uploads:
    post:
      summary: A video in the body becomes a camera that plays it once (or looped, `?loop`), every frame on the video's own clock, starting when its first viewer or subscriber connects (or after 10 s).
      description: The file is kept until the camera is removed. Images go to `/v1/detect`.
      security: [{ bearer: [] }, {}]
      parameters:
        - { name: id, in: query, required: false, description: "The camera's id; default `upload-<n>`.", schema: { type: string } }
        - { name: loop, in: query, required: false, schema: { type: boolean } }
      requestBody: { required: true, content: { video/*: { schema: { type: string, format: binary } }, application/octet-stream: { schema: { type: string, format: binary } } } }
      responses:
        "201": { description: The camera; its first status., content: { application/json: { schema: { $ref: "#/components/schemas/CameraStatus" } } } }
        "400": { description: A bad id or query, or an empty body., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "409": { description: The id is taken (`conflict`)., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "413": { description: Larger than `--max-upload-bytes`., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
        "415": { description: Not a video Content-Type, or not a video FFmpeg can play., content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /:
    get:
      summary: The viewer page (HTML, with its scripts and style under `/viewer/`), outside the token check; it asks for the token when the server has one.
      responses:
        "200": { description: The page., content: { text/html: { schema: { type: string } } } }
  /healthz:
    get:
      summary: The process is alive.
      responses:
        "200": { description: Alive., content: { application/json: { schema: { type: object, properties: { status: { const: ok } } } } } }
  /readyz:
    get:
      summary: Models loaded and every worker up.
      responses:
        "200": { description: Ready., content: { application/json: { schema: { type: object, properties: { status: { const: ready }, workers: { type: integer } } } } } }
        "503": { description: "`not_ready` or `shutting_down`.", content: { application/json: { schema: { $ref: "#/components/schemas/Error" } } } }
  /metrics:
    get:
      summary: Prometheus metrics.
      description: |
        `darf_http_requests_total{route,status}`, `darf_stage_seconds{stage}` (histogram; stages
        queue, decode, depth, darf, detect, ranging, total), `darf_queue_depth`,
        `darf_frames_dropped_total`, `darf_frames_total{transport,outcome}`, `darf_active_streams`,
        `darf_workers_up`, and the process metrics (`process_resident_memory_bytes`, ...).
      responses:
        "200": { description: Prometheus text format 0.0.4., content: { text/plain: { schema: { type: string } } } }
