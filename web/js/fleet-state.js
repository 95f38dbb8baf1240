// The dashboard's live model of the fleet, fed by the fleet-wide websocket (every
// robot, no frames) and refreshed from REST: what every view reads.

import { api } from "./api.js";
import { ClockCheck, ShoreClock } from "./clock.js";
import { RobotLatency } from "./latency.js";
import { LiveSocket } from "./live.js";

const KEEP_UPDATES = 120; // track updates kept per robot to match frames by frame_seq
const TRAIL_MS = 5000; // how long the locked target's trail is
const REFRESH_ROBOTS_MS = 10_000;

class RobotState {
  constructor(robotId) {
    this.robotId = robotId;
    this.online = false;
    this.lastSeenMs = null; // shore clock
    this.status = null;
    this.latest = null; // latest TrackUpdate
    this.updates = new Map(); // frame_seq -> TrackUpdate, bounded
    this.trail = []; // { atMs, trackId, x, y } centres (normalised) of the locked target
    this.latency = new RobotLatency();
    this.clockCheck = new ClockCheck();
  }

  applyView(view) {
    this.online = view.online;
    this.lastSeenMs = Math.max(this.lastSeenMs ?? 0, view.last_seen_at_us / 1000);
    if (view.status) this.status = view.status;
    if (view.tracks && (!this.latest || view.tracks.seq > this.latest.seq)) this.addUpdate(view.tracks);
  }

  addUpdate(update) {
    if (this.latest && update.frame_seq < this.latest.frame_seq && update.seq > this.latest.seq) {
      // the edge restarted: frame numbers begin again
      this.updates.clear();
      this.trail = [];
    }
    this.latest = update;
    this.updates.set(update.frame_seq, update);
    if (this.updates.size > KEEP_UPDATES) this.updates.delete(this.updates.keys().next().value);
    const locked = update.tracks.find((t) => t.track_id === update.locked_track_id);
    const atMs = update.captured_at_us / 1000;
    if (locked) {
      const b = locked.bbox_norm;
      this.trail.push({ atMs, trackId: locked.track_id, x: b.x + b.width / 2, y: b.y + b.height / 2 });
    }
    while (this.trail.length && this.trail[0].atMs < atMs - TRAIL_MS) this.trail.shift();
  }

  /** The locked track of the latest update, or null. */
  lockedTrack() {
    const update = this.latest;
    return update?.tracks.find((t) => t.track_id === update.locked_track_id) ?? null;
  }
}

export class FleetState extends EventTarget {
  constructor() {
    super();
    this.robots = new Map();
    this.clock = new ShoreClock();
    this.connected = false;
    this.socket = null;
    this.notifyScheduled = false;
  }

  robot(robotId) {
    let robot = this.robots.get(robotId);
    if (!robot) {
      robot = new RobotState(robotId);
      this.robots.set(robotId, robot);
    }
    return robot;
  }

  start() {
    this.socket = new LiveSocket(
      { robots: ["*"], frames: false },
      {
        message: (message, arrivalMs) => this.onMessage(message, arrivalMs),
        connected: (connected) => {
          this.connected = connected;
          this.emit("connection");
        },
        pong: (sentMs, receivedMs, serverTimeUs) => {
          if (Number.isFinite(serverTimeUs)) this.clock.addSample(sentMs, receivedMs, serverTimeUs);
        },
        failed: () => this.emit("socket-failed"),
      },
    );
    this.refresh();
    this.refreshTimer = setInterval(() => this.refresh(), REFRESH_ROBOTS_MS);
  }

  stop() {
    clearInterval(this.refreshTimer);
    this.socket?.close();
  }

  /** Robots only in the fleet log (offline) come from REST; live ones from the socket too. */
  async refresh() {
    try {
      for (const view of await api.robots()) this.robot(view.robot_id).applyView(view);
      this.changed();
    } catch (error) {
      if (error.status === 401) this.emit("unauthorized");
    }
  }

  onMessage(message, arrivalMs) {
    const arrivalShoreMs = this.clock.toShoreMs(arrivalMs);
    switch (message.type) {
      case "snapshot":
        for (const view of message.robots) this.robot(view.robot_id).applyView(view);
        break;
      case "track": {
        const robot = this.robot(message.robot_id);
        robot.online = true;
        robot.lastSeenMs = arrivalShoreMs;
        robot.addUpdate(message.update);
        robot.latency.addTrack(arrivalShoreMs, arrivalShoreMs - message.update.captured_at_us / 1000);
        this.emit("track", message.robot_id);
        break;
      }
      case "status": {
        const robot = this.robot(message.robot_id);
        robot.online = true;
        robot.lastSeenMs = arrivalShoreMs;
        robot.status = message.status;
        robot.clockCheck.add(arrivalShoreMs, message.status.sent_at_us);
        this.emit("status", message.robot_id);
        break;
      }
      case "event": {
        const event = message.event;
        if (event.robot_id && (event.kind === "robot_online" || event.kind === "robot_offline")) {
          this.robot(event.robot_id).online = event.kind === "robot_online";
        }
        this.dispatchEvent(new CustomEvent("fleet-event", { detail: event }));
        break;
      }
      case "lagged":
        // a snapshot follows; the gap's history is in the fleet log (replay)
        break;
      default:
        break;
    }
    this.changed();
  }

  emit(name, robotId) {
    this.dispatchEvent(new CustomEvent(name, { detail: robotId }));
  }

  /** Coalesces "something changed" notifications to one per animation frame. */
  changed() {
    if (this.notifyScheduled) return;
    this.notifyScheduled = true;
    requestAnimationFrame(() => {
      this.notifyScheduled = false;
      this.emit("change");
    });
  }
}
