// The dashboard's entry point: login, the views behind #/fleet, #/robot/<id> and
// #/replay/<id>, keyboard shortcuts and the theme.

import { api } from "./api.js";
import { CommandLog } from "./commands.js";
import { $ } from "./dom.js";
import { LogPanel } from "./events.js";
import { FleetState } from "./fleet-state.js";
import { FleetView } from "./fleet.js";
import { ReplayView } from "./replay.js";
import { RobotView } from "./robot.js";

const views = ["login", "fleet", "robot", "replay"];

function show(name) {
  for (const view of views) $(`#view-${view}`).hidden = view !== name;
  document.body.dataset.view = name;
  for (const link of document.querySelectorAll("[data-nav]")) link.classList.toggle("active", link.dataset.nav === name);
}

// --- theme: sunlight (light, high contrast) by default, night on request ---------
const theme = localStorage.getItem("seatrack-theme") ?? "sunlight";
document.documentElement.dataset.theme = theme;
$("#theme-toggle").addEventListener("click", () => {
  const next = document.documentElement.dataset.theme === "sunlight" ? "night" : "sunlight";
  document.documentElement.dataset.theme = next;
  localStorage.setItem("seatrack-theme", next);
});

// --- login -------------------------------------------------------------------
$("#login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const error = $("#login-error");
  error.textContent = "";
  try {
    await api.login($("#login-username").value, $("#login-password").value);
    $("#login-password").value = "";
    await start();
  } catch (e) {
    error.textContent = e.status === 401 ? "wrong user name or password" : e.message;
  }
});

$("#logout").addEventListener("click", async () => {
  try {
    await api.logout();
  } finally {
    location.hash = "";
    location.reload();
  }
});

let app = null;

async function boot() {
  try {
    await start();
  } catch {
    show("login");
    $("#login-username").focus();
  }
}

async function start() {
  const me = await api.me();
  const session = { username: me.username, role: me.role, canCommand: me.can_command };
  document.body.classList.toggle("viewer", !session.canCommand);
  $("#user-name").textContent = `${me.username} (${me.role})`;
  $("#viewer-banner").hidden = session.canCommand;
  for (const control of document.querySelectorAll(".command")) control.disabled = !session.canCommand;
  $("#topbar-session").hidden = false;

  const fleet = new FleetState();
  const robotCommands = new CommandLog($("#command-log"), { showRobot: false });
  const fleetCommands = new CommandLog($("#fleet-command-log"), { showRobot: true });
  const robotView = new RobotView($("#view-robot"), fleet, robotCommands, session);
  const replayView = new ReplayView($("#view-replay"), fleet);
  const fleetView = new FleetView($("#view-fleet"), fleet, {
    canCommand: session.canCommand,
    onOpen: (robotId) => (location.hash = `#/robot/${encodeURIComponent(robotId)}`),
    onReplay: (robotId) => (location.hash = `#/replay/${encodeURIComponent(robotId)}`),
    onStop: (robotId) => fleetCommands.send(robotId, { type: "stop" }),
  });
  new LogPanel($("#log-panel"), fleet);
  fleet.addEventListener("connection", () => {
    const badge = $("#connection");
    badge.textContent = fleet.connected ? "live" : "reconnecting…";
    badge.className = `badge ${fleet.connected ? "online" : "offline"}`;
  });
  fleet.addEventListener("unauthorized", () => location.reload());
  // A socket that keeps dropping may mean the session expired (12 h): back to sign-in.
  fleet.addEventListener("socket-failed", () => api.me().catch((error) => error.status === 401 && location.reload()));
  fleet.start();
  app = { fleet, robotView, replayView, fleetView, session };
  window.seatrack = { inspectRobotView: () => robotView.inspect() };
  route();
}

function route() {
  if (!app) return;
  const [, view, rawId] = location.hash.split("/");
  const robotId = rawId ? decodeURIComponent(rawId) : null;
  app.fleetView.show(false);
  if (view === "robot" && robotId) {
    app.replayView.close();
    show("robot");
    app.robotView.open(robotId);
  } else if (view === "replay") {
    app.robotView.close();
    show("replay");
    app.replayView.open(robotId);
  } else {
    app.robotView.close();
    app.replayView.close();
    show("fleet");
    app.fleetView.show(true);
  }
}

window.addEventListener("hashchange", route);

// --- keyboard: Space or S = STOP, Escape or R = release (in the robot view) ---------
window.addEventListener(
  "keydown",
  (event) => {
    if (!app || document.body.dataset.view !== "robot" || event.ctrlKey || event.metaKey || event.altKey) return;
    const target = event.target;
    if (target instanceof HTMLInputElement || target instanceof HTMLSelectElement || target instanceof HTMLTextAreaElement) return;
    if (event.key === " " || event.key === "s" || event.key === "S") {
      event.preventDefault(); // Space must not also press a focused button
      if (!event.repeat) app.robotView.stop();
    } else if (event.key === "Escape" || event.key === "r" || event.key === "R") {
      event.preventDefault();
      if (!app.robotView.cancelDrag() && !event.repeat) app.robotView.release();
    }
  },
  true,
);
// A focused button is pressed on Space's keyup: swallow that too, so Space only stops.
window.addEventListener(
  "keyup",
  (event) => {
    if (app && document.body.dataset.view === "robot" && event.key === " " && !(event.target instanceof HTMLInputElement)) event.preventDefault();
  },
  true,
);

boot();
