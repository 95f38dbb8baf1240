// Tiny DOM helpers: building elements without innerHTML (no markup from data).

/** el("li", {class: "x", "data-id": 3}, child, "text", ...) */
export function el(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export const $ = (selector, root = document) => root.querySelector(selector);

/** "12:03:44" in local time from unix µs. */
export function clockTime(us) {
  return new Date(us / 1000).toLocaleTimeString([], { hour12: false });
}

/** "3 s ago", "4 min ago" from a shore-clock ms time and the shore's now. */
export function ago(ms, nowMs) {
  if (!ms) return "never";
  const s = Math.max(0, (nowMs - ms) / 1000);
  if (s < 2) return "now";
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  if (s < 172800) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}
