// The events and audit-log panel: fleet events live from the websocket (backfilled
// from REST at start and after reconnects), the command audit log re-read whenever a
// command event arrives.

import { api } from "./api.js";
import { $, clockTime, el } from "./dom.js";

const KEEP_EVENTS = 200;

export class LogPanel {
  constructor(root, fleet) {
    this.root = root;
    this.fleet = fleet;
    this.seen = new Set();
    this.auditTimer = null;
    fleet.addEventListener("fleet-event", (event) => {
      this.addEvent(event.detail, true);
      if (event.detail.kind === "command" || event.detail.kind === "command_refused") this.refreshAuditSoon();
    });
    fleet.addEventListener("connection", () => fleet.connected && this.load());
    for (const tab of root.querySelectorAll("[data-tab]")) {
      tab.addEventListener("click", () => this.showTab(tab.dataset.tab));
    }
  }

  showTab(name) {
    for (const tab of this.root.querySelectorAll("[data-tab]")) tab.classList.toggle("active", tab.dataset.tab === name);
    $("#events", this.root).hidden = name !== "events";
    $("#audit", this.root).hidden = name !== "audit";
  }

  async load() {
    try {
      const events = await api.events(100);
      for (const event of events.reverse()) this.addEvent(event, false);
    } catch {
      // the live stream keeps filling the panel; the next reconnect retries
    }
    this.refreshAudit();
  }

  addEvent(event, live) {
    if (this.seen.has(event.event_id)) return;
    this.seen.add(event.event_id);
    const list = $("#events", this.root);
    const item = el(
      "li",
      { class: `event ${event.kind}${live ? " fresh" : ""}`, "data-kind": event.kind },
      el("time", {}, clockTime(event.at_us)),
      el("span", { class: "event-robot" }, event.robot_id ?? "fleet"),
      el("span", { class: "event-kind" }, event.kind.replace("_", " ")),
      el("span", { class: "event-detail" }, event.detail),
    );
    // newest first, by time (backfilled ones may be older than live ones)
    const after = [...list.children].find((child) => Number(child.dataset.atUs) < event.at_us);
    item.dataset.atUs = event.at_us;
    list.insertBefore(item, after ?? null);
    while (list.children.length > KEEP_EVENTS) list.lastElementChild.remove();
  }

  refreshAuditSoon() {
    clearTimeout(this.auditTimer);
    this.auditTimer = setTimeout(() => this.refreshAudit(), 300);
  }

  async refreshAudit() {
    let entries;
    try {
      entries = await api.audit(50);
    } catch {
      return;
    }
    $("#audit", this.root).replaceChildren(
      ...entries.map((entry) =>
        el(
          "li",
          { class: `audit ${entry.outcome}`, "data-outcome": entry.outcome, "data-action": entry.action_type },
          el("time", {}, clockTime(entry.issued_at_us)),
          el("span", { class: "event-robot" }, entry.robot_id),
          el("span", { class: "event-kind" }, `${entry.issued_by}: ${entry.action_type}`),
          el("span", { class: "event-detail" }, entry.outcome + (entry.reason ? ` (${entry.reason}${entry.detail ? `: ${entry.detail}` : ""})` : "")),
        ),
      ),
    );
  }
}
