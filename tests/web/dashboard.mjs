// The dashboard's browser test driver, run by tests/it/web_dashboard.rs against a real
// shore with simulated robots. Debian's headless Chromium through playwright-core (no
// bundled browser). It drives the dashboard as an operator and as a viewer, and
// reports each step as one JSON line on stdout; steps whose effect must be checked
// on the robot's side wait for the Rust test to answer "ok" on stdin after it has
// seen that effect in the edge's own data (Zenoh tracks/status, the MCU simulator).
//
// Environment: SEATRACK_URL, SEATRACK_ROBOT, SEATRACK_OPERATOR_USER/_PASSWORD,
// SEATRACK_VIEWER_USER/_PASSWORD, SEATRACK_SCREENSHOT (PNG path), CHROMIUM
// (default /usr/bin/chromium).

import { createInterface } from "node:readline";
import { chromium } from "playwright-core";

const STEP_MS = 20_000;
const env = (name) => {
  const value = process.env[name];
  if (!value) throw new Error(`${name} is not set`);
  return value;
};
const url = env("SEATRACK_URL");
const robotId = env("SEATRACK_ROBOT");
const screenshot = env("SEATRACK_SCREENSHOT");

function report(step, fields = {}) {
  process.stdout.write(`${JSON.stringify({ step, ...fields })}\n`);
}

// Answers from the Rust side, one line each, in order.
const answers = [];
const waiters = [];
createInterface({ input: process.stdin }).on("line", (line) => {
  const waiter = waiters.shift();
  if (waiter) waiter(line);
  else answers.push(line);
});
/** Reports `step` and waits until the Rust test confirms it on the edge's side. */
async function confirmed(step, fields) {
  report(step, fields);
  const line = answers.length ? answers.shift() : await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`no answer from the test for ${step}`)), 60_000);
    waiters.push((value) => {
      clearTimeout(timer);
      resolve(value);
    });
  });
  if (line !== "ok") throw new Error(`the test refused ${step}: ${line}`);
}

// Every request any page makes, to prove nothing is fetched from outside the shore.
const foreign = [];

async function login(context, username, password) {
  const page = await context.newPage();
  page.on("pageerror", (error) => report("page_error", { message: String(error) }));
  page.on("request", (request) => {
    const target = new URL(request.url());
    if (target.protocol !== "data:" && target.origin !== new URL(url).origin) foreign.push(request.url());
  });
  await page.goto(url);
  await page.locator("#login-username").fill(username);
  await page.locator("#login-password").fill(password);
  await page.locator("#login-form button[type=submit]").click();
  await page.locator("#view-fleet").waitFor({ state: "visible", timeout: STEP_MS });
  return page;
}

const inspect = (page) => page.evaluate(() => window.seatrack.inspectRobotView());

async function openRobot(page) {
  await page.locator(`tr[data-robot-id="${robotId}"] td.robot-id a`).click({ timeout: STEP_MS });
  await page.locator("#view-robot").waitFor({ state: "visible", timeout: STEP_MS });
  await page.waitForFunction(() => window.seatrack.inspectRobotView().framesPainted >= 2, null, { timeout: STEP_MS });
}

/** A digest of the video canvas's pixels. */
const canvasDigest = (page, selector) =>
  page.evaluate((sel) => {
    const canvas = document.querySelector(sel);
    const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
    let hash = 0;
    let distinct = new Set();
    for (let i = 0; i < data.length; i += 4 * 97) {
      hash = (hash * 31 + data[i] + 7 * data[i + 1] + 13 * data[i + 2]) >>> 0;
      if (distinct.size < 64) distinct.add(data[i] >> 4);
    }
    return { hash, distinct: distinct.size };
  }, selector);

/** The newest command row for `action` settles; returns its state and text. */
async function commandOutcome(page, action, previousCount) {
  const rows = page.locator(`#command-log li[data-action="${action}"]`);
  await page.waitForFunction(
    ([a, n]) => document.querySelectorAll(`#command-log li[data-action="${a}"]`).length > n,
    [action, previousCount],
    { timeout: STEP_MS },
  );
  const row = rows.first();
  await page.waitForFunction((el) => el.dataset.state !== "pending", await row.elementHandle(), { timeout: STEP_MS });
  return { state: await row.getAttribute("data-state"), text: await row.innerText() };
}
const commandCount = (page, action) => page.locator(`#command-log li[data-action="${action}"]`).count();

/** A lockable candidate box as drawn (page coordinates), the largest, or null. */
async function candidate(page, { exceptLocked }) {
  const view = await inspect(page);
  const inside = (b) => {
    const cx = b.x + b.width / 2;
    const cy = b.y + b.height / 2;
    return cx > view.image.x && cx < view.image.x + view.image.width && cy > view.image.y && cy < view.image.y + view.image.height;
  };
  const boxes = view.boxes.filter(
    (b) => b.class !== "region" && b.state !== "tentative" && b.state !== "lost" && !(exceptLocked && b.locked) && b.width > 6 && b.height > 6 && inside(b),
  );
  boxes.sort((a, b) => b.width * b.height - a.width * a.height);
  return boxes[0] ?? null;
}

async function waitForCandidate(page, options) {
  const deadline = Date.now() + STEP_MS;
  for (;;) {
    const box = await candidate(page, options);
    if (box) return box;
    if (Date.now() > deadline) throw new Error(`no candidate box drawn: ${JSON.stringify(await inspect(page))}`);
    await page.waitForFunction((seq) => window.seatrack.inspectRobotView().frameSeq !== seq, (await inspect(page)).frameSeq, { timeout: STEP_MS });
  }
}

async function operator(browser) {
  const context = await browser.newContext({ viewport: { width: 1280, height: 800 }, deviceScaleFactor: 1 });
  const page = await login(context, env("SEATRACK_OPERATOR_USER"), env("SEATRACK_OPERATOR_PASSWORD"));
  report("logged_in", { role: "operator" });
  await page.locator(`tr[data-robot-id="${robotId}"].online`).waitFor({ timeout: STEP_MS });
  // The robot known only from the fleet log stays listed, offline and greyed.
  const offline = page.locator(`tr[data-robot-id="${env("SEATRACK_OFFLINE_ROBOT")}"].offline`);
  await offline.waitFor({ timeout: STEP_MS });
  const online = page.locator(`tr[data-robot-id="${robotId}"]`);
  const background = (row) => row.evaluate((el) => getComputedStyle(el).backgroundColor);
  const [offlineBackground, onlineBackground] = [await background(offline), await background(online)];
  if (offlineBackground === onlineBackground) throw new Error(`the offline robot is not greyed (${offlineBackground})`);
  const offlineLink = await offline.locator(".col-link").innerText();
  if (offlineLink !== "offline") throw new Error(`the offline robot's link reads ${offlineLink}`);
  const fleetRows = await page.locator("#fleet-rows tr").count();
  report("fleet", { rows: fleetRows, offline_background: offlineBackground, last_seen: await offline.locator(".col-seen").innerText() });

  await openRobot(page);
  const first = await canvasDigest(page, "#video");
  const painted = (await inspect(page)).framesPainted;
  await page.waitForFunction((n) => window.seatrack.inspectRobotView().framesPainted >= n + 3, painted, { timeout: STEP_MS });
  const second = await canvasDigest(page, "#video");
  if (first.hash === second.hash) throw new Error("the video canvas did not change while frames arrived");
  if (second.distinct < 4) throw new Error(`the video canvas looks blank: ${JSON.stringify(second)}`);
  report("frames", { painted: (await inspect(page)).framesPainted, decoder: (await inspect(page)).decoder });

  // Release with Escape first: the edge drops the lock and auto-lock stays off, so
  // the click below is the only thing that can lock a candidate.
  const releases = await commandCount(page, "release");
  await page.keyboard.press("Escape");
  const release = await commandOutcome(page, "release", releases);
  if (release.state !== "accepted") throw new Error(`release not accepted: ${release.text}`);
  await confirmed("released");
  await page.waitForFunction(() => window.seatrack.inspectRobotView().lockedTrackId === null, null, { timeout: STEP_MS });
  report("release_shown");

  // Click a candidate's box: the edge locks that track and it is highlighted.
  let clicked = null;
  for (let attempt = 0; attempt < 5 && clicked === null; attempt++) {
    const box = await waitForCandidate(page, { exceptLocked: true });
    const selects = await commandCount(page, "select_track");
    const misses = Number((await page.locator("#video").getAttribute("data-misses")) ?? 0);
    await page.mouse.click(box.x + box.width / 2, box.y + box.height / 2);
    // Either a command, or the box moved away before the click (the dashboard says "no target there").
    await page.waitForFunction(
      ([n, m]) => document.querySelectorAll('#command-log li[data-action="select_track"]').length > n || Number(document.querySelector("#video").dataset.misses ?? 0) > m,
      [selects, misses],
      { timeout: STEP_MS },
    );
    if ((await commandCount(page, "select_track")) === selects) {
      report("click_missed", { track_id: box.track_id });
      continue;
    }
    const outcome = await commandOutcome(page, "select_track", selects);
    if (outcome.state === "accepted") clicked = box.track_id;
    else report("click_rejected", { track_id: box.track_id, text: outcome.text }); // the candidate vanished meanwhile
  }
  if (clicked === null) throw new Error("no click on a candidate was accepted");
  await confirmed("clicked", { track_id: clicked });
  await page.waitForFunction(
    (id) => {
      const view = window.seatrack.inspectRobotView();
      return view.lockedTrackId === id && view.boxes.some((b) => b.locked && b.track_id === id) && !view.boxes.some((b) => b.locked && b.track_id !== id);
    },
    clicked,
    { timeout: STEP_MS },
  );
  await page.locator(`#targets li.locked[data-track-id="${clicked}"]`).waitFor({ timeout: STEP_MS });
  report("click_highlighted", { track_id: clicked });
  await page.screenshot({ path: screenshot });
  report("screenshot", { path: screenshot });

  // Drag a rectangle around the locked candidate: the edge locks a region and the
  // highlight moves from the candidate to the region.
  const target = (await inspect(page)).boxes.find((b) => b.track_id === clicked) ?? (await waitForCandidate(page, { exceptLocked: false }));
  const margin = 12;
  const image = (await inspect(page)).image;
  // A box at the image's edge: keep the drag on the image.
  const clampX = (x) => Math.min(image.x + image.width - 3, Math.max(image.x + 3, x));
  const clampY = (y) => Math.min(image.y + image.height - 3, Math.max(image.y + 3, y));
  const regions = await commandCount(page, "select_region");
  await page.mouse.move(clampX(target.x - margin), clampY(target.y - margin));
  await page.mouse.down();
  await page.mouse.move(clampX(target.x + target.width / 2), clampY(target.y + target.height / 2), { steps: 4 });
  await page.mouse.move(clampX(target.x + target.width + margin), clampY(target.y + target.height + margin), { steps: 4 });
  await page.mouse.up();
  const region = await commandOutcome(page, "select_region", regions);
  if (region.state !== "accepted") throw new Error(`region lock not accepted: ${region.text}`);
  await confirmed("region_locked");
  await page.waitForFunction(
    (id) => {
      const view = window.seatrack.inspectRobotView();
      return view.boxes.some((b) => b.locked && b.class === "region") && !view.boxes.some((b) => b.locked && b.track_id === id);
    },
    clicked,
    { timeout: STEP_MS },
  );
  const regionId = (await inspect(page)).lockedTrackId;
  report("highlight_moved", { from: clicked, to: regionId });

  // A command the robot refuses shows the reason: with a jet fault (the test sets it
  // on the MCU simulator), the MCU refuses Water and the edge rejects the command.
  await confirmed("fault_jets");
  const modes = await commandCount(page, "set_mode");
  await page.locator('[data-mode="water"]').click();
  const water = await commandOutcome(page, "set_mode", modes);
  if (water.state !== "rejected" || !water.text.includes("unavailable")) throw new Error(`water with a jet fault was not rejected as unavailable: ${water.text}`);
  // The edge keeps asking for water (with back-off) and the robot view says the MCU is not in it.
  const mismatch = page.locator("#robot-mcu-alert", { hasText: "not in water" });
  await mismatch.waitFor({ state: "visible", timeout: STEP_MS });
  report("mcu_mismatch_shown", { text: await mismatch.innerText() });
  await confirmed("rejection_shown", { text: water.text }); // the test clears the fault
  const autos = await commandCount(page, "set_mode");
  await page.locator('[data-mode="auto"]').click();
  const auto = await commandOutcome(page, "set_mode", autos);
  if (auto.state !== "accepted") throw new Error(`mode auto not accepted: ${auto.text}`);
  await page.locator("#robot-mcu-alert").waitFor({ state: "hidden", timeout: STEP_MS });

  // A silent MCU (the test silences the simulator): the robot view raises the alarm.
  await confirmed("mcu_silent");
  const silencedAt = Date.now();
  const silent = page.locator("#robot-mcu-alert.alarm", { hasText: "NOT ANSWERING" });
  await silent.waitFor({ state: "visible", timeout: STEP_MS });
  report("mcu_silence_shown", { shown_after_ms: Date.now() - silencedAt, text: await silent.innerText() });
  await confirmed("mcu_answering"); // the test lets it speak again
  await page.locator("#robot-mcu-alert").waitFor({ state: "hidden", timeout: STEP_MS });
  await page.locator('#events li[data-kind="mcu_health"]').first().waitFor({ state: "attached", timeout: STEP_MS });

  // Stream quality: the Low preset reaches the edge, and the dashboard shows it in force.
  const streams = await commandCount(page, "set_stream");
  await page.locator('[data-stream="low"]').click();
  const low = await commandOutcome(page, "set_stream", streams);
  if (low.state !== "accepted") throw new Error(`stream low not accepted: ${low.text}`);
  await confirmed("stream_low");
  await page.locator('[data-stream="low"].active').waitFor({ timeout: STEP_MS });
  // The frame byte-rate budget: typed in, it reaches the edge and the dashboard shows it.
  const budgets = await commandCount(page, "set_stream");
  await page.locator("#stream-budget").fill("300");
  await page.locator('#stream-budget-form button[type="submit"]').click();
  const budget = await commandOutcome(page, "set_stream", budgets);
  if (budget.state !== "accepted") throw new Error(`stream budget not accepted: ${budget.text}`);
  await confirmed("stream_budget");
  await page.locator("#st-stream", { hasText: "≤ 300 kbit/s" }).waitFor({ timeout: STEP_MS });

  // STOP from the keyboard (Space): it reaches the MCU simulator.
  const stops = await commandCount(page, "stop");
  await page.keyboard.press("Space");
  const stop = await commandOutcome(page, "stop", stops);
  if (stop.state !== "accepted") throw new Error(`stop not accepted: ${stop.text}`);
  await confirmed("stopped");
  await page.locator("#robot-stopped").waitFor({ state: "visible", timeout: STEP_MS });
  report("stop_shown");
  report("latency", {
    video: await page.locator("#lat-video").innerText(),
    video_rate: await page.locator("#lat-video-fps").innerText(),
    tracks: await page.locator("#lat-tracks").innerText(),
    clock: await page.locator("#lat-skew").innerText(),
    edge: await page.locator("#lat-edge-clock").innerText(),
  });

  return { context, page };
}

/** Resume from the button (the first command after the viewer's attempts), then the audit log and replay. */
async function resumeAndReplay({ context, page }) {
  const resumes = await commandCount(page, "resume");
  await page.locator("#btn-resume").click();
  const resume = await commandOutcome(page, "resume", resumes);
  if (resume.state !== "accepted") throw new Error(`resume not accepted: ${resume.text}`);
  await confirmed("resumed");
  await page.locator("#robot-stopped").waitFor({ state: "hidden", timeout: STEP_MS });

  // The audit log panel shows the commands.
  await page.locator("#log-panel [data-tab=audit]").click();
  await page.locator('#audit li[data-action="stop"][data-outcome="accepted"]').first().waitFor({ timeout: STEP_MS });
  await page.locator("#log-panel [data-tab=events]").click();
  await page.locator('#events li[data-kind="robot_online"]').first().waitFor({ timeout: STEP_MS });
  await page.locator('#events li[data-kind="command"]').first().waitFor({ timeout: STEP_MS });
  report("audit_shown");

  // Replay a recorded range: tracks and recorded frames play back.
  await page.goto(`${url}#/replay/${encodeURIComponent(robotId)}`);
  await page.locator("#view-replay").waitFor({ state: "visible", timeout: STEP_MS });
  await page.locator('[data-range-s="60"]').click();
  await page.locator("#replay-speed").selectOption("8");
  await page.locator("#replay-load").click();
  await page.waitForFunction(() => document.querySelector("#view-replay").dataset.replayState === "loaded", null, { timeout: STEP_MS });
  const loaded = await page.evaluate(() => ({ ...document.querySelector("#view-replay").dataset }));
  if (!(Number(loaded.replayUpdates) > 0 && Number(loaded.replayFrames) > 1)) throw new Error(`replay loaded too little: ${JSON.stringify(loaded)}`);
  const startUs = Number(await page.locator("#replay-canvas").getAttribute("data-position-us"));
  await page.locator("#replay-play").click();
  await page.waitForFunction(
    (start) => {
      const canvas = document.querySelector("#replay-canvas");
      return Number(canvas.dataset.framesDrawn) >= 2 && Number(canvas.dataset.positionUs) > start + 1_000_000;
    },
    startUs,
    { timeout: STEP_MS },
  );
  // The scrubber seeks: halfway along the timeline is halfway through the range.
  await page.locator("#replay-play").click(); // pause
  await page.locator("#replay-scrub").evaluate((input) => {
    input.value = "500";
    input.dispatchEvent(new Event("input", { bubbles: true }));
  });
  const seek = await page.evaluate(() => {
    const view = document.querySelector("#view-replay");
    const canvas = document.querySelector("#replay-canvas").dataset;
    return { playing: view.dataset.replayPlaying, positionUs: Number(canvas.positionUs), fromUs: Number(canvas.fromUs), toUs: Number(canvas.toUs) };
  });
  if (seek.playing !== "false") throw new Error("Play did not pause the replay");
  const middle = (seek.fromUs + seek.toUs) / 2;
  if (Math.abs(seek.positionUs - middle) > (seek.toUs - seek.fromUs) / 500) throw new Error(`the scrubber at half did not seek to the middle: ${JSON.stringify(seek)}`);
  report("scrubbed", seek);
  const replayed = await canvasDigest(page, "#replay-canvas");
  if (replayed.distinct < 4) throw new Error(`the replay canvas looks blank: ${JSON.stringify(replayed)}`);
  const drawn = Number(await page.locator("#replay-canvas").getAttribute("data-frames-drawn"));
  const csvHref = await page.locator("#export-csv").getAttribute("href");
  const csv = await page.request.get(new URL(csvHref, url).toString());
  const csvLines = (await csv.text()).trim().split("\n").length;
  if (!csv.ok() || csvLines < 2) throw new Error(`export gave ${csv.status()} with ${csvLines} lines`);
  report("replayed", { updates: Number(loaded.replayUpdates), frames: Number(loaded.replayFrames), frames_drawn: drawn, csv_lines: csvLines });
  await context.close();
}

async function viewer(browser) {
  const context = await browser.newContext({ viewport: { width: 1024, height: 768 } });
  const page = await login(context, env("SEATRACK_VIEWER_USER"), env("SEATRACK_VIEWER_PASSWORD"));
  const posts = [];
  page.on("request", (request) => request.method() === "POST" && request.url().includes("/commands") && posts.push(request.url()));
  report("logged_in", { role: "viewer" });
  await confirmed("viewer_start");
  await openRobot(page);
  for (const selector of ["#btn-stop", "#btn-release", "#btn-resume", '[data-mode="water"]', '[data-stream="high"]']) {
    if (!(await page.locator(selector).isDisabled())) throw new Error(`${selector} is enabled for a viewer`);
  }
  await page.locator("#viewer-banner").waitFor({ state: "visible", timeout: STEP_MS });
  // What would lock a target for an operator: a drag across the video, a click on a
  // box (or the middle, if the sea shows none right now), Space and Escape.
  const video = await page.locator("#video").boundingBox();
  await page.mouse.move(video.x + video.width * 0.4, video.y + video.height * 0.4);
  await page.mouse.down();
  await page.mouse.move(video.x + video.width * 0.6, video.y + video.height * 0.6, { steps: 4 });
  await page.mouse.up();
  const box = await candidate(page, { exceptLocked: false });
  const click = box ? { x: box.x + box.width / 2, y: box.y + box.height / 2 } : { x: video.x + video.width / 2, y: video.y + video.height / 2 };
  await page.mouse.click(click.x, click.y);
  await page.keyboard.press("Space");
  await page.keyboard.press("Escape");
  // A request issued after those inputs were handled: any command they caused was sent before it.
  await page.evaluate(() => fetch("/api/v1/auth/me").then((r) => r.json()));
  if (posts.length) throw new Error(`the viewer's page sent commands: ${posts}`);
  // The shore refuses a viewer's command even when sent by hand.
  const status = await page.evaluate(
    (id) => fetch(`/api/v1/robots/${id}/commands`, { method: "POST", headers: { "content-type": "application/json" }, body: '{"type":"stop"}' }).then((r) => r.status),
    robotId,
  );
  if (status !== 403) throw new Error(`a viewer's hand-made command got ${status}, not 403`);
  await confirmed("viewer_done", { refused_status: status });
  await context.close();
}

let browser;
try {
  browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: [
      "--headless",
      "--no-sandbox",
      "--disable-gpu",
      "--disable-background-networking",
      "--disable-quic",
      "--no-first-run",
      "--disable-component-update",
      "--disable-sync",
      // no --user-data-dir: playwright gives every launch a fresh temporary one itself
      // (and refuses the flag in launch())
    ],
  });
  report("browser", { version: browser.version() });
  const operatorPage = await operator(browser);
  await viewer(browser);
  await resumeAndReplay(operatorPage);
  if (foreign.length) throw new Error(`the dashboard fetched from outside the shore: ${foreign.join(", ")}`);
  report("only_shore_requests");
  report("done");
} catch (error) {
  report("failed", { message: String(error?.stack ?? error) });
  process.exitCode = 1;
} finally {
  await browser?.close();
  process.stdin.destroy();
}
