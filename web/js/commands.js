// Sending operator commands and showing each one's fate: pending -> accepted, or
// rejected with the robot's reason, or failed with the shore's error.

import { api } from "./api.js";
import { el } from "./dom.js";
import { wallMs } from "./clock.js";

const KEEP_ROWS = 8;

export function describeAction(action) {
  switch (action.type) {
    case "select_track":
      return `lock #${action.track_id}`;
    case "select_region": {
      const b = action.bbox_norm;
      return `lock region ${Math.round(b.width * 100)}×${Math.round(b.height * 100)} %`;
    }
    case "set_mode":
      return `mode ${action.mode}`;
    case "set_stream":
      if (action.change.max_kbps !== undefined && action.change.max_fps === undefined) return `stream budget ${action.change.max_kbps} kbit/s`;
      return `stream ${action.change.max_fps} fps, q${action.change.jpeg_quality}`;
    default:
      return action.type;
  }
}

/** The list under the controls; `send` posts a command and tracks it in the list. */
export class CommandLog {
  /** `showRobot`: name the robot in each row (the fleet view's list; the robot view's is for one). */
  constructor(list, { showRobot }) {
    this.list = list;
    this.showRobot = showRobot;
  }

  async send(robotId, action) {
    const startedMs = wallMs();
    const state = el("span", { class: "cmd-state" }, "pending…");
    const row = el(
      "li",
      { class: "cmd pending", "data-state": "pending", "data-action": action.type },
      el("span", { class: "cmd-what" }, this.showRobot ? `${robotId}: ${describeAction(action)}` : describeAction(action)),
      state,
    );
    this.list.prepend(row);
    while (this.list.children.length > KEEP_ROWS) this.list.lastElementChild.remove();
    const settle = (outcome, text) => {
      row.className = `cmd ${outcome}`;
      row.dataset.state = outcome;
      state.textContent = text;
    };
    try {
      const result = await api.command(robotId, action);
      const tookMs = Math.round(wallMs() - startedMs);
      if (result.outcome === "accepted") {
        settle("accepted", `accepted (${tookMs} ms)`);
      } else {
        settle("rejected", `rejected: ${result.reason}${result.detail ? ` — ${result.detail}` : ""}`);
      }
      return result;
    } catch (error) {
      const reasons = { 409: "robot offline", 403: "not allowed", 504: "no ack from the robot", 429: "too many commands" };
      settle("failed", `failed: ${reasons[error.status] ?? error.code} — ${error.message}`);
      return null;
    }
  }
}
