// The robot view: live video with every candidate's box, the locked target and its
// trail; click a box to lock it, drag a rectangle to lock a region; STOP, resume,
// release, mode and stream controls; status, latency and the command list.

import { wallMs } from "./clock.js";
import { $, ago, el } from "./dom.js";
import { drawLatencyPlot, formatMs } from "./latency.js";
import { LiveSocket } from "./live.js";
import { mcuAlert, mcuAlertLevel } from "./mcu.js";
import { boxAt, drawScene } from "./overlay.js";
import { LatestFrameDecoder } from "./video.js";

const DRAG_THRESHOLD_PX = 8;
const MIN_REGION_NORM = 0.01;
const STALE_VIDEO_MS = 3000;
const MISS_NOTICE_MS = 1500;
/** A frame is drawn with the track update of its own frame_seq, unless that is older than this many frames. */
const MAX_FRAME_LAG = 30;

export const STREAM_PRESETS = {
  low: { max_fps: 5.0, jpeg_quality: 40, scale: 0.5 },
  normal: { max_fps: 10.0, jpeg_quality: 60, scale: 0.5 },
  high: { max_fps: 15.0, jpeg_quality: 80, scale: 1.0 },
  pause: { max_fps: 0.0, jpeg_quality: null, scale: null },
};

export class RobotView {
  constructor(root, fleet, commands, session) {
    this.root = root;
    this.fleet = fleet;
    this.commands = commands;
    this.session = session;
    this.canvas = $("#video", root);
    this.plot = $("#latency-plot", root);
    this.robotId = null;
    this.socket = null;
    this.decoder = null;
    this.bitmap = null; // { bitmap, meta, arrivalMs, painted }
    this.framesPainted = 0;
    this.lastFrameShoreMs = null;
    this.drawn = { boxes: [], lockedTrackId: null, frameSeq: null };
    this.pointer = null; // { id, x0, y0, region }
    this.renderScheduled = false;
    this.targetsKey = "";
    this.bindControls();
    this.bindPointer();
    fleet.addEventListener("change", () => this.robotId && this.refreshPanels());
    fleet.addEventListener("track", (event) => event.detail === this.robotId && this.scheduleRender());
    new ResizeObserver(() => this.robotId && this.scheduleRender()).observe(this.canvas);
  }

  open(robotId) {
    if (this.robotId === robotId) return;
    this.close();
    this.robotId = robotId;
    $("#robot-title", this.root).textContent = robotId;
    this.decoder = new LatestFrameDecoder((bitmap, meta, arrivalMs) => this.onDecoded(bitmap, meta, arrivalMs));
    this.socket = new LiveSocket({ robots: [robotId], frames: true }, { frame: (frame, arrivalMs) => this.decoder.push(frame, arrivalMs) });
    this.tick = setInterval(() => this.onTick(), 500);
    this.targetsKey = "";
    this.refreshPanels();
    this.scheduleRender();
  }

  close() {
    if (!this.robotId) return;
    this.socket?.close();
    this.decoder?.close();
    clearInterval(this.tick);
    this.bitmap?.bitmap.close();
    this.bitmap = null;
    this.robotId = null;
    this.framesPainted = 0;
    this.lastFrameShoreMs = null;
    this.pointer = null;
  }

  robot() {
    return this.robotId ? this.fleet.robot(this.robotId) : null;
  }

  onDecoded(bitmap, meta, arrivalMs) {
    if (meta.robot_id !== this.robotId) {
      bitmap.close();
      return;
    }
    // A decoded frame not painted yet is replaced: latest-only up to the screen.
    this.bitmap?.bitmap.close();
    this.bitmap = { bitmap, meta, arrivalMs, painted: false };
    this.lastFrameShoreMs = this.fleet.clock.toShoreMs(arrivalMs);
    this.scheduleRender();
  }

  scheduleRender() {
    if (this.renderScheduled) return;
    this.renderScheduled = true;
    requestAnimationFrame(() => {
      this.renderScheduled = false;
      this.render();
    });
  }

  /** The track update to draw: the displayed frame's own, else the latest. */
  updateForFrame(robot) {
    const latest = robot.latest;
    const frame = this.bitmap?.meta;
    if (!frame || !latest) return latest;
    if (latest.frame_seq - frame.frame_seq > MAX_FRAME_LAG || latest.frame_seq < frame.frame_seq - MAX_FRAME_LAG) return latest;
    return robot.updates.get(frame.frame_seq) ?? latest;
  }

  render() {
    const robot = this.robot();
    if (!robot) return;
    const update = this.updateForFrame(robot);
    const region = this.pointer?.region ?? null;
    const message = this.videoMessage(robot);
    const trail = update ? robot.trail.filter((p) => p.atMs <= update.captured_at_us / 1000) : [];
    const aspect = update ? update.image.width_px / update.image.height_px : undefined;
    const { boxes, rect } = drawScene(this.canvas, { bitmap: this.bitmap?.bitmap, aspect, update, trail, region, message });
    this.drawn = { boxes, rect, lockedTrackId: update?.locked_track_id ?? null, frameSeq: this.bitmap?.meta.frame_seq ?? null };
    this.canvas.dataset.lockedTrackId = this.drawn.lockedTrackId ?? "";
    if (this.bitmap && !this.bitmap.painted) {
      this.bitmap.painted = true;
      this.framesPainted += 1;
      this.canvas.dataset.framesPainted = this.framesPainted;
      const paintedShoreMs = this.fleet.clock.toShoreMs(wallMs());
      robot.latency.addVideo(paintedShoreMs, paintedShoreMs - this.bitmap.meta.captured_at_us / 1000);
    }
  }

  videoMessage(robot) {
    if (this.notice && performance.now() < this.notice.untilMs) return this.notice.text;
    if (!robot.online) return "robot offline";
    if (robot.status?.stream.max_fps === 0) return "video paused (stream 0 fps)";
    if (!this.bitmap) return "waiting for video…";
    const ageMs = this.fleet.clock.shoreNowMs() - this.lastFrameShoreMs;
    if (ageMs > STALE_VIDEO_MS) return `no video for ${Math.round(ageMs / 1000)} s`;
    return null;
  }

  onTick() {
    this.scheduleRender();
    const robot = this.robot();
    if (robot) drawLatencyPlot(this.plot, robot.latency, this.fleet.clock.shoreNowMs());
  }

  // --- commands -------------------------------------------------------------

  send(action) {
    if (!this.robotId || !this.session.canCommand) return null;
    return this.commands.send(this.robotId, action);
  }

  stop() {
    return this.send({ type: "stop" });
  }

  release() {
    return this.send({ type: "release" });
  }

  bindControls() {
    $("#btn-stop", this.root).addEventListener("click", () => this.stop());
    $("#btn-resume", this.root).addEventListener("click", () => this.send({ type: "resume" }));
    $("#btn-release", this.root).addEventListener("click", () => this.release());
    for (const button of this.root.querySelectorAll("[data-mode]")) {
      button.addEventListener("click", () => this.send({ type: "set_mode", mode: button.dataset.mode }));
    }
    for (const button of this.root.querySelectorAll("[data-stream]")) {
      button.addEventListener("click", () => this.send({ type: "set_stream", change: STREAM_PRESETS[button.dataset.stream] }));
    }
    // The frame byte-rate budget (docs/protocol.md `max_kbps`): frames that do not fit are skipped on the robot.
    $("#stream-budget-form", this.root).addEventListener("submit", (event) => {
      event.preventDefault();
      const kbps = Number($("#stream-budget", this.root).value);
      if (Number.isInteger(kbps) && kbps >= 0 && kbps <= 1000000) this.send({ type: "set_stream", change: { max_kbps: kbps } });
    });
  }

  // --- pointer: click a box, drag a region ------------------------------------

  bindPointer() {
    const canvas = this.canvas;
    const local = (event) => {
      const bounds = canvas.getBoundingClientRect();
      return { x: event.clientX - bounds.left, y: event.clientY - bounds.top };
    };
    canvas.addEventListener("pointerdown", (event) => {
      if (!this.session.canCommand || !this.robotId || event.button !== 0) return;
      const { x, y } = local(event);
      this.pointer = { id: event.pointerId, x0: x, y0: y, region: null };
      canvas.setPointerCapture(event.pointerId);
      event.preventDefault();
    });
    canvas.addEventListener("pointermove", (event) => {
      const pointer = this.pointer;
      if (!pointer || pointer.id !== event.pointerId) return;
      const { x, y } = local(event);
      if (pointer.region || Math.hypot(x - pointer.x0, y - pointer.y0) > DRAG_THRESHOLD_PX) {
        pointer.region = {
          x: Math.min(x, pointer.x0),
          y: Math.min(y, pointer.y0),
          width: Math.abs(x - pointer.x0),
          height: Math.abs(y - pointer.y0),
        };
        this.scheduleRender();
      }
    });
    canvas.addEventListener("pointerup", (event) => {
      const pointer = this.pointer;
      if (!pointer || pointer.id !== event.pointerId) return;
      this.pointer = null;
      const { x, y } = local(event);
      if (pointer.region) {
        this.lockRegion(pointer.region);
      } else {
        const box = boxAt(this.drawn.boxes, x, y);
        if (box) this.send({ type: "select_track", track_id: box.track_id });
        else this.missed();
      }
      this.scheduleRender();
    });
    canvas.addEventListener("pointercancel", () => {
      this.pointer = null;
      this.scheduleRender();
    });
  }

  /** A click on no lockable box: say so on the video for a moment. */
  missed() {
    this.misses = (this.misses ?? 0) + 1;
    this.canvas.dataset.misses = this.misses;
    this.notice = { text: "No target there: click a box, or drag a rectangle", untilMs: performance.now() + MISS_NOTICE_MS };
    this.scheduleRender();
  }

  /** True when a drag was in progress (Escape cancels it instead of releasing). */
  cancelDrag() {
    if (!this.pointer) return false;
    this.pointer = null;
    this.scheduleRender();
    return true;
  }

  lockRegion(region) {
    const rect = this.drawn.rect;
    if (!rect) return;
    const clamp = (v) => Math.min(1, Math.max(0, v));
    const x0 = clamp((region.x - rect.x) / rect.width);
    const y0 = clamp((region.y - rect.y) / rect.height);
    const x1 = clamp((region.x + region.width - rect.x) / rect.width);
    const y1 = clamp((region.y + region.height - rect.y) / rect.height);
    if (x1 - x0 < MIN_REGION_NORM || y1 - y0 < MIN_REGION_NORM) return;
    this.send({ type: "select_region", bbox_norm: { x: x0, y: y0, width: x1 - x0, height: y1 - y0 } });
  }

  // --- panels -----------------------------------------------------------------

  refreshPanels() {
    const robot = this.robot();
    if (!robot) return;
    const status = robot.status;
    const nowMs = this.fleet.clock.shoreNowMs();
    const online = $("#robot-online", this.root);
    online.textContent = robot.online ? "online" : "offline";
    online.className = `badge ${robot.online ? "online" : "offline"}`;
    $("#robot-stopped", this.root).hidden = !status?.operator_stop;
    const alert = robot.online && status ? mcuAlert(status.mcu) : null;
    const banner = $("#robot-mcu-alert", this.root);
    banner.hidden = !alert;
    if (banner.textContent !== (alert ?? "")) banner.textContent = alert ?? "";
    banner.className = `mcu-alert ${alert ? mcuAlertLevel(status.mcu) : ""}`;
    this.root.classList.toggle("stopped", Boolean(status?.operator_stop));
    const locked = robot.lockedTrack();
    const battery = status?.battery;
    const fields = {
      "st-last-seen": ago(robot.lastSeenMs, nowMs),
      "st-mode": status ? `${status.mode}${status.mcu.mode_in_force && status.mcu.mode_in_force !== status.mode ? ` (MCU: ${status.mcu.mode_in_force})` : ""}` : "–",
      "st-water": status?.mcu.in_water === null || !status ? "–" : status.mcu.in_water ? "in water" : "on land",
      "st-battery": battery ? `${battery.percent === null ? "" : `${Math.round(battery.percent)} % · `}${battery.voltage_v.toFixed(1)} V` : "–",
      "st-camera": status?.camera ?? "–",
      "st-mcu": status
        ? `${status.mcu.health ?? status.mcu.link}` +
          (status.mcu.faults.length ? ` · faults: ${status.mcu.faults.join(", ")}` : "") +
          (status.mcu.stop_latched ? " · stop latched" : "") +
          (status.mcu.mode_failures ? ` · ${status.mcu.mode_failures} failed mode tries` : "") +
          (status.mcu.reboots ? ` · ${status.mcu.reboots} reboots` : "")
        : "–",
      "st-controller": status
        ? `${status.controller.engaged ? "engaged" : "not engaged"} · yaw ${status.controller.yaw_rate.toFixed(2)} · fwd ${status.controller.forward_speed.toFixed(2)}`
        : "–",
      "st-locked": locked ? `#${locked.track_id} ${locked.class} ${Math.round(locked.confidence * 100)}% (${locked.state})` : "none",
      "st-rates": status
        ? `capture ${status.rates.capture_fps.toFixed(0)} · detect ${status.rates.detect_fps.toFixed(0)} · stream ${status.rates.stream_fps.toFixed(0)} fps`
        : "–",
      "st-stream": status
        ? `≤ ${status.stream.max_fps} fps · q${status.stream.jpeg_quality} · ×${status.stream.scale}` +
          (status.stream.max_kbps > 0 ? ` · ≤ ${status.stream.max_kbps} kbit/s (${status.frames_over_budget ?? 0} skipped)` : "")
        : "–",
    };
    for (const [id, text] of Object.entries(fields)) $(`#${id}`, this.root).textContent = text;
    for (const button of this.root.querySelectorAll("[data-mode]")) button.classList.toggle("active", status?.mode === button.dataset.mode);
    for (const button of this.root.querySelectorAll("[data-stream]")) {
      const preset = STREAM_PRESETS[button.dataset.stream];
      button.classList.toggle("active", Boolean(status) && status.stream.max_fps === preset.max_fps && (preset.jpeg_quality === null || status.stream.jpeg_quality === preset.jpeg_quality));
    }
    this.refreshLatency(robot, nowMs);
    this.refreshTargets(robot);
  }

  refreshLatency(robot, nowMs) {
    const latency = robot.latency;
    $("#lat-video", this.root).textContent = formatMs(latency.video.recentMean(nowMs));
    $("#lat-video-fps", this.root).textContent = `${latency.video.rate(nowMs).toFixed(1)} fps on screen`;
    $("#lat-tracks", this.root).textContent = formatMs(latency.tracks.recentMean(nowMs));
    $("#lat-tracks-rate", this.root).textContent = `${latency.tracks.rate(nowMs).toFixed(1)} updates/s`;
    const clock = this.fleet.clock;
    const uncertainty = clock.uncertaintyMs;
    $("#lat-skew", this.root).textContent =
      uncertainty === null ? "measuring…" : `browser→shore ${clock.offsetMs >= 0 ? "+" : ""}${clock.offsetMs.toFixed(1)} ms, skew est. ±${uncertainty.toFixed(1)} ms`;
    const ahead = robot.clockCheck.edgeAheadMs((uncertainty ?? 0) + 1);
    const edge = $("#lat-edge-clock", this.root);
    edge.textContent = ahead > 0
      ? `edge clock ≥ ${Math.round(ahead)} ms ahead of shore: negative latencies shown as 0 (${latency.clamped} clamped)`
      : robot.clockCheck.minOneWayMs === null
        ? "edge clock: no status yet"
        : robot.clockCheck.minOneWayMs < 0
          ? "edge clock consistent with the shore's (within the estimate)"
          : `edge clock consistent (min one-way ${formatMs(robot.clockCheck.minOneWayMs)})`;
    edge.classList.toggle("warn", ahead > 0);
  }

  refreshTargets(robot) {
    const update = robot.latest;
    const tracks = (update?.tracks ?? []).filter((t) => t.state !== "lost");
    tracks.sort((a, b) => (b.track_id === update.locked_track_id) - (a.track_id === update.locked_track_id) || b.confidence - a.confidence);
    const key = tracks.map((t) => `${t.track_id}:${t.state}:${t.track_id === update.locked_track_id}:${Math.round(t.confidence * 20)}`).join(",");
    if (key === this.targetsKey) return;
    this.targetsKey = key;
    const list = $("#targets", this.root);
    list.replaceChildren(
      ...tracks.map((track) => {
        const locked = track.track_id === update.locked_track_id;
        const lockable = !locked && track.state !== "tentative" && track.class !== "region" && this.session.canCommand;
        return el(
          "li",
          { class: locked ? "target locked" : "target", "data-track-id": track.track_id },
          el("span", { class: "target-name" }, `${locked ? "LOCKED " : ""}#${track.track_id} ${track.class}`),
          el("span", { class: "target-meta" }, `${Math.round(track.confidence * 100)}% · ${track.state}`),
          locked
            ? el("span", { class: "target-locked" }, "following")
            : el("button", { class: "small", disabled: !lockable, onclick: () => this.send({ type: "select_track", track_id: track.track_id }) }, "Lock"),
        );
      }),
    );
    if (tracks.length === 0) list.append(el("li", { class: "empty" }, "no candidates"));
  }

  /** For the browser test and debugging: what the overlay drew, in page coordinates. */
  inspect() {
    const bounds = this.canvas.getBoundingClientRect();
    return {
      robotId: this.robotId,
      framesPainted: this.framesPainted,
      frameSeq: this.drawn.frameSeq,
      lockedTrackId: this.drawn.lockedTrackId,
      boxes: this.drawn.boxes.map((b) => ({ ...b, x: b.x + bounds.left, y: b.y + bounds.top })),
      image: this.drawn.rect ? { ...this.drawn.rect, x: this.drawn.rect.x + bounds.left, y: this.drawn.rect.y + bounds.top } : null,
      decoder: this.decoder ? { decoded: this.decoder.decoded, dropped: this.decoder.dropped, failed: this.decoder.failed } : null,
    };
  }
}
