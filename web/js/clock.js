// Clocks. Three are involved: the edge's (capture and send timestamps), the shore's
// and this browser's. Latency is "screen time minus capture time", so the browser's
// clock is first mapped onto the shore's, NTP-style: every websocket ping carries the
// browser time it left at, the pong carries the shore's time, and
//   offset = server_time - (sent + received) / 2,  uncertainty = round trip / 2.
// The sample with the shortest round trip of the last few wins (its uncertainty is
// the smallest). Edge and shore are expected to run NTP/chrony; ClockCheck (per robot)
// proves a skew between them when a message appears to arrive before it was sent.

/**
 * Wall-clock milliseconds. Date.now(), not performance.timeOrigin + performance.now():
 * the edge stamps with the wall clock, and the monotonic one drifts away from it
 * whenever NTP steps or slews the system clock.
 */
export const wallMs = () => Date.now();

const KEEP_SAMPLES = 8;

export class ShoreClock {
  constructor() {
    this.samples = [];
  }

  /** One ping/pong exchange: browser times in ms, the shore's in µs. */
  addSample(sentMs, receivedMs, serverTimeUs) {
    const roundTripMs = Math.max(0, receivedMs - sentMs);
    const offsetMs = serverTimeUs / 1000 - (sentMs + receivedMs) / 2;
    const sample = { roundTripMs, offsetMs };
    const best = this.best();
    // Irreconcilable with the best sample: a clock was stepped. Start afresh.
    if (best && Math.abs(offsetMs - best.offsetMs) > (roundTripMs + best.roundTripMs) / 2 + 1) this.samples = [];
    this.samples.push(sample);
    if (this.samples.length > KEEP_SAMPLES) this.samples.shift();
  }

  best() {
    if (this.samples.length === 0) return null;
    return this.samples.reduce((a, b) => (b.roundTripMs < a.roundTripMs ? b : a));
  }

  /** Shore clock minus browser clock, ms (0 until the first pong). */
  get offsetMs() {
    return this.best()?.offsetMs ?? 0;
  }

  /** ± ms the offset may be off by; null until measured. */
  get uncertaintyMs() {
    const best = this.best();
    return best ? best.roundTripMs / 2 : null;
  }

  /** Now, on the shore's clock, in ms. */
  shoreNowMs() {
    return wallMs() + this.offsetMs;
  }

  /** A browser wall time (ms) on the shore's clock. */
  toShoreMs(browserMs) {
    return browserMs + this.offsetMs;
  }
}

const CHECK_WINDOW_MS = 60_000;

/**
 * Per robot: the smallest "arrival (shore clock) minus sent_at (edge clock)" over the
 * last minute, from status messages (stamped just before publishing). It is transit
 * plus skew, so a negative value proves the edge clock is ahead of the shore's by at
 * least that much; latencies are then clamped at zero and flagged.
 */
export class ClockCheck {
  constructor() {
    this.samples = []; // { atMs, oneWayMs }
  }

  add(arrivalShoreMs, sentAtUs) {
    this.samples.push({ atMs: arrivalShoreMs, oneWayMs: arrivalShoreMs - sentAtUs / 1000 });
    const horizon = arrivalShoreMs - CHECK_WINDOW_MS;
    while (this.samples.length && this.samples[0].atMs < horizon) this.samples.shift();
  }

  /** Minimum one-way time over the last minute, ms, or null. */
  get minOneWayMs() {
    if (this.samples.length === 0) return null;
    return Math.min(...this.samples.map((s) => s.oneWayMs));
  }

  /**
   * How far the edge is proven ahead of the shore, ms (0 when not proven): beyond
   * `toleranceMs`, the browser-to-shore uncertainty plus the clocks' 1 ms resolution.
   */
  edgeAheadMs(toleranceMs) {
    const min = this.minOneWayMs;
    return min !== null && min < -toleranceMs ? -min : 0;
  }
}
