// The shore's websocket (/api/v1/ws, docs/shore.md): JSON messages and binary JPEG
// frames, with reconnects and the ping/pong that keeps the shore clock estimate fresh.

import { wallMs } from "./clock.js";

const PING_EVERY_MS = 5000;
const PONG_TIMEOUT_MS = 10000;
const QUICK_PINGS = 6;
const QUICK_PING_MS = 300;
const RETRY_MIN_MS = 500;
const RETRY_MAX_MS = 5000;

const decoder = new TextDecoder();

/** Splits a binary frame message: 4-byte big-endian header length, JSON header, JPEG. */
export function parseFrameMessage(buffer) {
  if (buffer.byteLength < 4) return null;
  const length = new DataView(buffer).getUint32(0);
  if (4 + length > buffer.byteLength) return null;
  let meta;
  try {
    meta = JSON.parse(decoder.decode(new Uint8Array(buffer, 4, length)));
  } catch {
    return null;
  }
  const jpeg = new Blob([new Uint8Array(buffer, 4 + length)], { type: "image/jpeg" });
  return { meta, jpeg };
}

/**
 * One websocket subscription. `handlers` may have: message(json, arrivalMs),
 * frame({meta, jpeg}, arrivalMs), connected(bool), pong(sentMs, receivedMs, serverTimeUs),
 * failed() (the upgrade was refused or the socket keeps dropping).
 */
export class LiveSocket {
  constructor({ robots, frames }, handlers) {
    this.subscription = { type: "subscribe", robots, frames };
    this.handlers = handlers;
    this.retryMs = RETRY_MIN_MS;
    this.closed = false;
    this.socket = null;
    this.pingSentMs = null;
    this.connected = false;
    this.open();
  }

  open() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const socket = new WebSocket(`${scheme}//${location.host}/api/v1/ws`);
    socket.binaryType = "arraybuffer";
    this.socket = socket;
    socket.onopen = () => {
      this.retryMs = RETRY_MIN_MS;
      socket.send(JSON.stringify(this.subscription));
      this.setConnected(true);
      this.quickPings = QUICK_PINGS;
      this.ping();
      this.pingTimer = setInterval(() => this.ping(), PING_EVERY_MS);
    };
    socket.onmessage = (event) => {
      const arrivalMs = wallMs();
      if (typeof event.data === "string") {
        let message;
        try {
          message = JSON.parse(event.data);
        } catch {
          return;
        }
        if (message.type === "pong" && this.pingSentMs !== null) {
          this.handlers.pong?.(this.pingSentMs, arrivalMs, message.server_time_us);
          this.pingSentMs = null;
          // A few quick pings after connecting, so the clock estimate settles at once.
          if (this.quickPings > 0) {
            this.quickPings -= 1;
            setTimeout(() => this.ping(), QUICK_PING_MS);
          }
          return;
        }
        this.handlers.message?.(message, arrivalMs);
      } else {
        const frame = parseFrameMessage(event.data);
        if (frame) this.handlers.frame?.(frame, arrivalMs);
      }
    };
    socket.onclose = () => {
      clearInterval(this.pingTimer);
      this.setConnected(false);
      if (this.closed) return;
      this.handlers.failed?.();
      setTimeout(() => !this.closed && this.open(), this.retryMs);
      this.retryMs = Math.min(RETRY_MAX_MS, this.retryMs * 2);
    };
  }

  ping() {
    if (this.socket.readyState !== WebSocket.OPEN) return;
    if (this.pingSentMs !== null && wallMs() - this.pingSentMs > PONG_TIMEOUT_MS) {
      this.socket.close(); // a silent socket: reconnect
      return;
    }
    if (this.pingSentMs !== null) return;
    this.pingSentMs = wallMs();
    this.socket.send(JSON.stringify({ type: "ping" }));
  }

  setConnected(connected) {
    if (this.connected === connected) return;
    this.connected = connected;
    this.handlers.connected?.(connected);
  }

  close() {
    this.closed = true;
    clearInterval(this.pingTimer);
    this.socket?.close();
  }
}
