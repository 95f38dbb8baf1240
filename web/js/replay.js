// Mission replay from the fleet log: pick a robot and a time range, load its track
// updates (paged by seq) and recorded frames, play them back on a canvas with a
// timeline scrubber at 0.5x-8x, export the range as CSV or JSON Lines.

import { api } from "./api.js";
import { $, clockTime, el } from "./dom.js";
import { drawScene } from "./overlay.js";

const MAX_UPDATES = 300_000;
const FRAME_MAX_AGE_US = 2_000_000; // a recorded frame older than this is not shown
const BITMAP_CACHE = 24;
const TRAIL_US = 5_000_000;

/** "2026-12-15T16:05:09" in local time, for datetime-local inputs. */
function toLocalInput(ms) {
  const d = new Date(ms);
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())}T${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

/** Index of the last item with captured_at_us <= t, or -1. */
function lastAtOrBefore(items, t) {
  let lo = 0;
  let hi = items.length - 1;
  let found = -1;
  while (lo <= hi) {
    const mid = (lo + hi) >> 1;
    if (items[mid].captured_at_us <= t) {
      found = mid;
      lo = mid + 1;
    } else hi = mid - 1;
  }
  return found;
}

export class ReplayView {
  constructor(root, fleet) {
    this.root = root;
    this.fleet = fleet;
    this.canvas = $("#replay-canvas", root);
    this.updates = [];
    this.frames = [];
    this.fromUs = 0;
    this.toUs = 0;
    this.positionUs = 0;
    this.playing = false;
    this.bitmaps = new Map(); // url -> ImageBitmap (insertion order = age)
    this.loadingUrl = null;
    this.framesDrawn = new Set();
    this.lastTick = null;
    this.bind();
  }

  bind() {
    const r = this.root;
    $("#replay-load", r).addEventListener("click", () => this.load());
    $("#replay-play", r).addEventListener("click", () => (this.playing ? this.pause() : this.play()));
    $("#replay-scrub", r).addEventListener("input", (event) => {
      this.seek(this.fromUs + (Number(event.target.value) / 1000) * (this.toUs - this.fromUs));
    });
    for (const button of r.querySelectorAll("[data-range-s]")) {
      button.addEventListener("click", () => {
        const now = this.fleet.clock.shoreNowMs(); // the fleet log is on the robots' clocks, kept with the shore's
        this.setRange(now - Number(button.dataset.rangeS) * 1000, now);
      });
    }
    $("#replay-mission", r).addEventListener("change", (event) => {
      const [from, to] = event.target.value.split(":").map(Number);
      if (from) this.setRange(from / 1000, to ? to / 1000 : this.fleet.clock.shoreNowMs());
    });
    $("#replay-robot", r).addEventListener("change", () => this.loadMissions());
    for (const id of ["#replay-from", "#replay-to"]) $(id, r).addEventListener("change", () => this.updateExportLinks());
    new ResizeObserver(() => this.draw()).observe(this.canvas);
  }

  /** Shows the view for `robotId` (null keeps the current choice). */
  open(robotId) {
    const select = $("#replay-robot", this.root);
    const ids = [...this.fleet.robots.keys()].sort();
    if (robotId && !ids.includes(robotId)) ids.push(robotId);
    const current = robotId ?? select.value;
    select.replaceChildren(...ids.map((id) => el("option", { value: id, selected: id === current }, id)));
    if (!$("#replay-from", this.root).value) {
      const now = this.fleet.clock.shoreNowMs();
      this.setRange(now - 5 * 60_000, now);
    }
    this.loadMissions();
    this.updateExportLinks();
    this.draw();
  }

  close() {
    this.pause();
  }

  setRange(fromMs, toMs) {
    $("#replay-from", this.root).value = toLocalInput(fromMs);
    $("#replay-to", this.root).value = toLocalInput(toMs);
    this.updateExportLinks();
  }

  range() {
    const from = new Date($("#replay-from", this.root).value).getTime();
    const to = new Date($("#replay-to", this.root).value).getTime();
    if (!Number.isFinite(from) || !Number.isFinite(to)) return null;
    // datetime-local has whole seconds: include all of the last one
    return { fromUs: from * 1000, toUs: to * 1000 + 999_999 };
  }

  async loadMissions() {
    const robotId = $("#replay-robot", this.root).value;
    const select = $("#replay-mission", this.root);
    select.replaceChildren(el("option", { value: "" }, "Mission…"));
    if (!robotId) return;
    try {
      const missions = await api.missions(robotId);
      for (const m of missions.slice(-20).reverse()) {
        const label = `${clockTime(m.started_at_us)} – ${m.ended_at_us ? clockTime(m.ended_at_us) : "now"}`;
        select.append(el("option", { value: `${m.started_at_us}:${m.ended_at_us ?? ""}` }, label));
      }
    } catch {
      // missions are a convenience; the range inputs still work
    }
  }

  updateExportLinks() {
    const robotId = $("#replay-robot", this.root).value;
    const range = this.range();
    for (const format of ["csv", "jsonl"]) {
      const link = $(`#export-${format}`, this.root);
      if (robotId && range) {
        link.href = api.exportUrl(robotId, format, range.fromUs, range.toUs);
        link.setAttribute("download", `${robotId}-${range.fromUs}.${format}`);
        link.removeAttribute("aria-disabled");
      } else {
        link.removeAttribute("href");
        link.setAttribute("aria-disabled", "true");
      }
    }
  }

  setInfo(text, isError = false) {
    const info = $("#replay-info", this.root);
    info.textContent = text;
    info.classList.toggle("error", isError);
  }

  async load() {
    const robotId = $("#replay-robot", this.root).value;
    const range = this.range();
    if (!robotId || !range || range.fromUs >= range.toUs) {
      this.setInfo("pick a robot and a range whose start is before its end", true);
      return;
    }
    this.pause();
    this.setInfo("loading…");
    this.root.dataset.replayState = "loading";
    try {
      const updates = [];
      let after;
      for (;;) {
        const page = await api.tracks(robotId, range.fromUs, range.toUs, after);
        updates.push(...page.updates);
        if (page.next_after_seq === null || page.updates.length === 0 || updates.length >= MAX_UPDATES) break;
        after = page.next_after_seq;
      }
      const frames = await api.frames(robotId, range.fromUs, range.toUs);
      updates.sort((a, b) => a.captured_at_us - b.captured_at_us);
      frames.sort((a, b) => a.captured_at_us - b.captured_at_us);
      this.updates = updates;
      this.frames = frames;
      for (const bitmap of this.bitmaps.values()) bitmap.close();
      this.bitmaps.clear();
      this.framesDrawn.clear();
      const first = Math.min(updates[0]?.captured_at_us ?? Infinity, frames[0]?.captured_at_us ?? Infinity);
      const last = Math.max(updates.at(-1)?.captured_at_us ?? -Infinity, frames.at(-1)?.captured_at_us ?? -Infinity);
      this.fromUs = Number.isFinite(first) ? first : range.fromUs;
      this.toUs = Number.isFinite(last) ? Math.max(last, this.fromUs + 1) : range.toUs;
      this.positionUs = this.fromUs;
      this.root.dataset.replayState = "loaded";
      this.root.dataset.replayUpdates = updates.length;
      this.root.dataset.replayFrames = frames.length;
      const capped = updates.length >= MAX_UPDATES ? ` (capped at ${MAX_UPDATES}; shorten the range)` : "";
      this.setInfo(
        updates.length || frames.length
          ? `${robotId}: ${updates.length} track updates, ${frames.length} recorded frames, ${((this.toUs - this.fromUs) / 1e6).toFixed(1)} s${capped}`
          : `${robotId}: nothing recorded in this range`,
      );
      $("#replay-play", this.root).disabled = updates.length + frames.length === 0;
      this.draw();
    } catch (error) {
      this.root.dataset.replayState = "error";
      this.setInfo(`could not load: ${error.message}`, true);
    }
  }

  play() {
    if (!this.updates.length && !this.frames.length) return;
    if (this.positionUs >= this.toUs) this.positionUs = this.fromUs;
    this.playing = true;
    this.root.dataset.replayPlaying = "true";
    $("#replay-play", this.root).textContent = "Pause";
    this.lastTick = performance.now();
    requestAnimationFrame((t) => this.tick(t));
  }

  pause() {
    this.playing = false;
    this.root.dataset.replayPlaying = "false";
    $("#replay-play", this.root).textContent = "Play";
  }

  tick(now) {
    if (!this.playing) return;
    const speed = Number($("#replay-speed", this.root).value) || 1;
    this.positionUs = Math.min(this.toUs, this.positionUs + (now - this.lastTick) * 1000 * speed);
    this.lastTick = now;
    this.draw();
    if (this.positionUs >= this.toUs) this.pause();
    else requestAnimationFrame((t) => this.tick(t));
  }

  seek(positionUs) {
    this.positionUs = Math.max(this.fromUs, Math.min(this.toUs, positionUs));
    this.draw();
  }

  /** The recorded frame to show now: loaded ones only; starts loading the wanted one. */
  frameBitmap() {
    const index = lastAtOrBefore(this.frames, this.positionUs);
    if (index < 0) return null;
    const wanted = this.frames[index];
    if (this.positionUs - wanted.captured_at_us > FRAME_MAX_AGE_US) return null;
    this.fetchFrame(wanted);
    if (this.frames[index + 1]) this.fetchFrame(this.frames[index + 1]);
    for (let i = index; i >= 0 && this.positionUs - this.frames[i].captured_at_us <= FRAME_MAX_AGE_US; i--) {
      const bitmap = this.bitmaps.get(this.frames[i].url);
      if (bitmap) return { bitmap, frame: this.frames[i] };
    }
    return null;
  }

  async fetchFrame(frame) {
    if (this.bitmaps.has(frame.url) || this.loadingUrl) return;
    this.loadingUrl = frame.url;
    try {
      const response = await fetch(frame.url, { credentials: "same-origin" });
      if (response.ok) {
        const bitmap = await createImageBitmap(await response.blob());
        this.bitmaps.set(frame.url, bitmap);
        while (this.bitmaps.size > BITMAP_CACHE) {
          const [oldest, old] = this.bitmaps.entries().next().value;
          old.close();
          this.bitmaps.delete(oldest);
        }
      }
    } catch {
      // a frame deleted by retention or a network blip: play on with tracks only
    } finally {
      this.loadingUrl = null;
    }
    if (!this.playing) this.draw();
  }

  draw() {
    const index = lastAtOrBefore(this.updates, this.positionUs);
    const update = index >= 0 ? this.updates[index] : null;
    const trail = [];
    if (update?.locked_track_id !== null && update) {
      for (let i = index; i >= 0 && update.captured_at_us - this.updates[i].captured_at_us <= TRAIL_US; i--) {
        const u = this.updates[i];
        const t = u.tracks.find((track) => track.track_id === u.locked_track_id);
        if (t) trail.unshift({ atMs: u.captured_at_us / 1000, trackId: t.track_id, x: t.bbox_norm.x + t.bbox_norm.width / 2, y: t.bbox_norm.y + t.bbox_norm.height / 2 });
      }
    }
    const shown = this.frameBitmap();
    if (shown) this.framesDrawn.add(shown.frame.url);
    const message = this.updates.length || this.frames.length ? (shown ? null : this.frames.length ? null : "no recorded frames: tracks only") : "load a range to replay";
    const aspect = update ? update.image.width_px / update.image.height_px : undefined;
    drawScene(this.canvas, { bitmap: shown?.bitmap, aspect, update, trail, region: null, message });
    const span = this.toUs - this.fromUs;
    if (span > 0) {
      $("#replay-scrub", this.root).value = String(Math.round(((this.positionUs - this.fromUs) / span) * 1000));
      $("#replay-time", this.root).textContent = `${clockTime(this.positionUs)} · ${((this.positionUs - this.fromUs) / 1e6).toFixed(1)} / ${(span / 1e6).toFixed(1)} s`;
    }
    this.canvas.dataset.positionUs = Math.round(this.positionUs);
    this.canvas.dataset.fromUs = this.fromUs;
    this.canvas.dataset.toUs = this.toUs;
    this.canvas.dataset.framesDrawn = this.framesDrawn.size;
  }
}
