// The MCU link's health as an operator alert: one line of text when the robot's
// STM32 link is anything but healthy (RobotStatus.mcu, docs/protocol.md), else null.
// The fleet row and the robot view both show it, so a silent or rebooted MCU is never
// mistaken for a working one.

const HEALTH_TEXT = {
  unresponsive: "MCU NOT ANSWERING — motion stopped",
  rebooted: "MCU REBOOTED — re-arming",
  disconnected: "MCU DISCONNECTED",
  connecting: "MCU connecting",
};

// `mcu` is RobotStatus.mcu (fields added in schema 1 may be missing from older edges).
export function mcuAlert(mcu) {
  if (!mcu) return null;
  const parts = [];
  const health = mcu.health ?? null;
  if (health && health !== "connected") parts.push(HEALTH_TEXT[health] ?? `MCU ${health}`);
  else if (!health && mcu.link !== "connected") parts.push(`MCU ${mcu.link}`);
  if (mcu.stop_latched) parts.push("MCU stop latched");
  if (mcu.watchdog_stopped) parts.push("MCU watchdog stopped");
  if (mcu.reconciled === false && health === "connected") {
    const wanted = mcu.mode_wanted ?? "stopped";
    const error = mcu.last_mode_error ? `: ${mcu.last_mode_error}` : "";
    parts.push(`MCU not in ${wanted} (in force: ${mcu.mode_in_force ?? "?"}; ${mcu.mode_failures ?? 0} failed tries${error})`);
  }
  return parts.length ? parts.join(" · ") : null;
}

// How serious the alert is: "alarm" when the robot cannot be driven, "notice" otherwise.
export function mcuAlertLevel(mcu) {
  const health = mcu?.health ?? null;
  if (health === "unresponsive" || health === "rebooted" || health === "disconnected") return "alarm";
  return "notice";
}
