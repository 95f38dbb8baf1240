// The fleet view: every robot the shore knows, online or not (offline ones stay
// listed, greyed), with mode, battery, fps, link latency, locked target, last seen.
// Rows are kept and only their text updated, so a button never moves or vanishes
// under a finger between press and release.

import { $, ago, el } from "./dom.js";
import { formatMs } from "./latency.js";
import { mcuAlert, mcuAlertLevel } from "./mcu.js";

const REDRAW_MS = 250;
const COLUMNS = ["link", "mode", "battery", "fps", "latency", "locked", "seen"];

export class FleetView {
  constructor(root, fleet, { onOpen, onReplay, onStop, canCommand }) {
    this.root = root;
    this.fleet = fleet;
    this.handlers = { onOpen, onReplay, onStop };
    this.canCommand = canCommand;
    this.visible = false;
    this.lastDraw = 0;
    this.rows = new Map(); // robot_id -> { tr, cells, stop }
    fleet.addEventListener("change", () => this.maybeRender());
    setInterval(() => this.visible && this.render(), 1000); // "last seen" keeps counting
  }

  show(visible) {
    this.visible = visible;
    if (visible) this.render();
  }

  maybeRender() {
    if (!this.visible) return;
    if (performance.now() - this.lastDraw < REDRAW_MS) {
      clearTimeout(this.pending);
      this.pending = setTimeout(() => this.render(), REDRAW_MS);
      return;
    }
    this.render();
  }

  render() {
    this.lastDraw = performance.now();
    const nowMs = this.fleet.clock.shoreNowMs();
    const robots = [...this.fleet.robots.values()].sort((a, b) => b.online - a.online || a.robotId.localeCompare(b.robotId));
    const body = $("#fleet-rows", this.root);
    robots.forEach((robot, index) => {
      const row = this.rowFor(robot.robotId);
      this.fill(row, robot, nowMs);
      if (body.children[index] !== row.tr) body.insertBefore(row.tr, body.children[index] ?? null);
    });
    $("#fleet-empty", this.root).hidden = robots.length > 0;
    $("#fleet-count", this.root).textContent = `${robots.filter((r) => r.online).length} online · ${robots.length} known`;
  }

  rowFor(robotId) {
    let row = this.rows.get(robotId);
    if (row) return row;
    const cells = Object.fromEntries(COLUMNS.map((name) => [name, el("td", { class: `col-${name}` })]));
    const stop = el("button", { class: "small stop-small", onclick: () => this.handlers.onStop(robotId) }, "STOP");
    const tr = el(
      "tr",
      { class: "robot", "data-robot-id": robotId },
      el("td", { class: "robot-id" }, el("a", { href: `#/robot/${encodeURIComponent(robotId)}` }, robotId)),
      COLUMNS.map((name) => cells[name]),
      el(
        "td",
        { class: "actions" },
        el("button", { class: "small", onclick: () => this.handlers.onOpen(robotId) }, "Open"),
        el("button", { class: "small", onclick: () => this.handlers.onReplay(robotId) }, "Replay"),
        stop,
      ),
    );
    row = { tr, cells, stop };
    this.rows.set(robotId, row);
    return row;
  }

  fill(row, robot, nowMs) {
    const status = robot.online ? robot.status : null;
    const locked = robot.online ? robot.lockedTrack() : null;
    const battery = robot.status?.battery;
    const set = (name, text, className = "") => {
      const cell = row.cells[name];
      if (cell.textContent !== text) cell.textContent = text;
      const wanted = `col-${name}${className ? ` ${className}` : ""}`;
      if (cell.className !== wanted) cell.className = wanted;
    };
    row.tr.classList.toggle("online", robot.online);
    row.tr.classList.toggle("offline", !robot.online);
    const stopped = Boolean(status?.operator_stop);
    const alert = status ? mcuAlert(status.mcu) : null;
    if (alert) {
      const text = `online${stopped ? " · STOPPED" : ""} · ${alert}`;
      set("link", text, `mcu-alert ${mcuAlertLevel(status.mcu)}`);
    } else {
      set("link", robot.online ? (stopped ? "online · STOPPED" : "online") : "offline", robot.online ? (stopped ? "stopped" : "ok") : "off");
    }
    set("mode", status ? status.mode : "–");
    const percent = battery?.percent;
    set(
      "battery",
      battery ? (percent === null ? `${battery.voltage_v.toFixed(1)} V` : `${Math.round(percent)} %`) : "–",
      percent !== null && percent !== undefined && percent < 20 ? "warn" : "",
    );
    set("fps", status ? status.rates.capture_fps.toFixed(0) : "–", "num");
    set("latency", robot.online ? formatMs(robot.latency.tracks.recentMean(nowMs)) : "–", "num");
    set("locked", locked ? `#${locked.track_id} ${locked.class}` : "–");
    set("seen", ago(robot.lastSeenMs, nowMs));
    row.stop.disabled = !this.canCommand || !robot.online;
  }
}
