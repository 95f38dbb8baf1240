// Capture -> screen latency per robot: per-second buckets of the last minute (no
// growing arrays), and the small plot of them.

const BUCKETS = 60;

class Series {
  constructor() {
    this.buckets = new Map(); // second -> { count, sum, max }
    this.last = null;
  }

  add(atMs, valueMs) {
    const second = Math.floor(atMs / 1000);
    let bucket = this.buckets.get(second);
    if (!bucket) {
      bucket = { count: 0, sum: 0, max: 0 };
      this.buckets.set(second, bucket);
      for (const key of this.buckets.keys()) {
        if (key <= second - BUCKETS) this.buckets.delete(key);
      }
    }
    bucket.count += 1;
    bucket.sum += valueMs;
    bucket.max = Math.max(bucket.max, valueMs);
    this.last = valueMs;
  }

  /** Mean over the last `seconds` full and current seconds, or null. */
  recentMean(nowMs, seconds = 3) {
    const now = Math.floor(nowMs / 1000);
    let count = 0;
    let sum = 0;
    for (let s = now - seconds; s <= now; s++) {
      const bucket = this.buckets.get(s);
      if (bucket) {
        count += bucket.count;
        sum += bucket.sum;
      }
    }
    return count ? sum / count : null;
  }

  /** Frames (or updates) per second over the last full seconds. */
  rate(nowMs, seconds = 3) {
    const now = Math.floor(nowMs / 1000);
    let count = 0;
    for (let s = now - seconds; s < now; s++) count += this.buckets.get(s)?.count ?? 0;
    return count / seconds;
  }

  points(nowMs) {
    const now = Math.floor(nowMs / 1000);
    const points = [];
    for (let s = now - BUCKETS + 1; s <= now; s++) {
      const bucket = this.buckets.get(s);
      points.push(bucket ? { mean: bucket.sum / bucket.count, max: bucket.max } : null);
    }
    return points;
  }
}

/** Latencies of one robot: video (capture -> frame painted) and tracks (capture -> update received). */
export class RobotLatency {
  constructor() {
    this.video = new Series();
    this.tracks = new Series();
    this.clamped = 0; // samples that came out negative (clock skew) and were shown as 0
  }

  addVideo(atMs, latencyMs) {
    this.video.add(atMs, this.clamp(latencyMs));
  }

  addTrack(atMs, latencyMs) {
    this.tracks.add(atMs, this.clamp(latencyMs));
  }

  clamp(latencyMs) {
    if (latencyMs >= 0) return latencyMs;
    this.clamped += 1;
    return 0;
  }
}

const fmt = (ms) => (ms === null || ms === undefined ? "–" : ms < 10 ? ms.toFixed(1) : Math.round(ms).toString());
export const formatMs = (ms) => (ms === null || ms === undefined ? "–" : `${fmt(ms)} ms`);

/** Draws the last minute of video and track latency into `canvas` (CSS size is kept). */
export function drawLatencyPlot(canvas, latency, nowMs) {
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth;
  const height = canvas.clientHeight;
  if (canvas.width !== Math.round(width * ratio) || canvas.height !== Math.round(height * ratio)) {
    canvas.width = Math.round(width * ratio);
    canvas.height = Math.round(height * ratio);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  const style = getComputedStyle(canvas);
  ctx.fillStyle = style.getPropertyValue("--plot-bg") || "#fff";
  ctx.fillRect(0, 0, width, height);
  const video = latency.video.points(nowMs);
  const tracks = latency.tracks.points(nowMs);
  const top = Math.max(50, ...video.filter(Boolean).map((p) => p.max), ...tracks.filter(Boolean).map((p) => p.mean));
  const scaleTop = niceCeiling(top);
  const y = (ms) => height - 14 - (ms / scaleTop) * (height - 22);
  const x = (i) => 4 + (i / (BUCKETS - 1)) * (width - 8);
  ctx.strokeStyle = style.getPropertyValue("--plot-grid") || "#888";
  ctx.lineWidth = 1;
  ctx.font = "bold 11px system-ui, sans-serif";
  ctx.fillStyle = style.getPropertyValue("--plot-text") || "#000";
  for (const ms of [0, scaleTop / 2, scaleTop]) {
    ctx.beginPath();
    ctx.moveTo(0, y(ms));
    ctx.lineTo(width, y(ms));
    ctx.stroke();
    ctx.fillText(`${Math.round(ms)} ms`, 4, Math.max(10, y(ms) - 2));
  }
  ctx.fillText("−60 s", 4, height - 2);
  ctx.fillText("now", width - 26, height - 2);
  const line = (points, pick, color, widthPx) => {
    ctx.strokeStyle = color;
    ctx.lineWidth = widthPx;
    ctx.beginPath();
    let drawing = false;
    points.forEach((p, i) => {
      if (!p) {
        drawing = false;
        return;
      }
      if (drawing) ctx.lineTo(x(i), y(pick(p)));
      else ctx.moveTo(x(i), y(pick(p)));
      drawing = true;
    });
    ctx.stroke();
  };
  line(video, (p) => p.max, style.getPropertyValue("--plot-video-max") || "#c00", 1);
  line(video, (p) => p.mean, style.getPropertyValue("--plot-video") || "#d00", 2.5);
  line(tracks, (p) => p.mean, style.getPropertyValue("--plot-tracks") || "#00c", 2.5);
}

function niceCeiling(ms) {
  for (const step of [50, 100, 200, 500, 1000, 2000, 5000, 10000]) if (ms <= step) return step;
  return Math.ceil(ms / 10000) * 10000;
}
