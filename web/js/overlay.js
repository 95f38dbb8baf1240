// Drawing a frame and its tracks on a canvas: the image letterboxed into the canvas,
// every candidate's box with id, class and confidence, the locked target highlighted
// with its trail. Shared by the live robot view and replay. Boxes are placed with
// bbox_norm (streamed frames may be scaled).

const COLORS = {
  candidate: "#00e5ff",
  tentative: "#b0b0b0",
  locked: "#ffe600",
  outline: "#000000",
  label: "#000000",
  labelText: "#ffffff",
  lockedLabelText: "#000000",
  region: "#ffffff",
};

/** Sizes the canvas backing store to its CSS box; returns the CSS size. */
export function fitCanvas(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth;
  const height = canvas.clientHeight;
  const w = Math.max(1, Math.round(width * ratio));
  const h = Math.max(1, Math.round(height * ratio));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return { ctx, width, height };
}

/** Where an image of `aspect` (w/h) sits in a canvas, letterboxed. */
export function imageRect(width, height, aspect) {
  if (!aspect || !Number.isFinite(aspect)) aspect = 4 / 3;
  let w = width;
  let h = width / aspect;
  if (h > height) {
    h = height;
    w = height * aspect;
  }
  return { x: (width - w) / 2, y: (height - h) / 2, width: w, height: h };
}

function strokeBox(ctx, x, y, w, h, color, lineWidth, dashed) {
  ctx.setLineDash(dashed ? [6, 4] : []);
  ctx.strokeStyle = COLORS.outline;
  ctx.lineWidth = lineWidth + 3;
  ctx.strokeRect(x, y, w, h);
  ctx.strokeStyle = color;
  ctx.lineWidth = lineWidth;
  ctx.strokeRect(x, y, w, h);
  ctx.setLineDash([]);
}

function label(ctx, text, x, y, locked, topLimit) {
  ctx.font = `bold ${locked ? 16 : 14}px system-ui, sans-serif`;
  const padding = 4;
  const width = ctx.measureText(text).width + 2 * padding;
  const height = locked ? 22 : 19;
  const top = y - height < topLimit ? y : y - height;
  ctx.fillStyle = locked ? COLORS.locked : COLORS.label;
  ctx.fillRect(x, top, width, height);
  ctx.fillStyle = locked ? COLORS.lockedLabelText : COLORS.labelText;
  ctx.fillText(text, x + padding, top + height - 5);
}

/**
 * Draws `bitmap` (or a dark field when null) and `update`'s tracks; returns the boxes
 * as drawn, in CSS pixels of the canvas, for hit-testing:
 * [{ track_id, class, state, confidence, locked, x, y, width, height }].
 */
export function drawScene(canvas, { bitmap, aspect, update, trail, region, message }) {
  const { ctx, width, height } = fitCanvas(canvas);
  ctx.fillStyle = "#101418";
  ctx.fillRect(0, 0, width, height);
  const imageAspect = bitmap ? bitmap.width / bitmap.height : aspect;
  const rect = imageRect(width, height, imageAspect);
  if (bitmap) ctx.drawImage(bitmap, rect.x, rect.y, rect.width, rect.height);
  const boxes = [];
  if (update) {
    const lockedId = update.locked_track_id;
    // Coasting predictions can drift off the image: what is not on it is not drawn or hit.
    const onImage = (b) => b.x < 1 && b.x + b.width > 0 && b.y < 1 && b.y + b.height > 0;
    const tracks = update.tracks.filter((t) => t.state !== "lost" && onImage(t.bbox_norm));
    ctx.save();
    ctx.beginPath();
    ctx.rect(rect.x, rect.y, rect.width, rect.height);
    ctx.clip();
    // the locked target last, on top
    tracks.sort((a, b) => (a.track_id === lockedId) - (b.track_id === lockedId));
    if (trail && trail.length > 1) {
      ctx.strokeStyle = COLORS.locked;
      ctx.lineWidth = 3;
      ctx.beginPath();
      let previousId = null;
      for (const point of trail) {
        const px = rect.x + point.x * rect.width;
        const py = rect.y + point.y * rect.height;
        if (point.trackId === previousId) ctx.lineTo(px, py);
        else ctx.moveTo(px, py);
        previousId = point.trackId;
      }
      ctx.stroke();
    }
    for (const track of tracks) {
      const b = track.bbox_norm;
      const box = {
        track_id: track.track_id,
        class: track.class,
        state: track.state,
        confidence: track.confidence,
        locked: track.track_id === lockedId,
        x: rect.x + b.x * rect.width,
        y: rect.y + b.y * rect.height,
        width: b.width * rect.width,
        height: b.height * rect.height,
      };
      boxes.push(box);
      const color = box.locked ? COLORS.locked : track.state === "tentative" ? COLORS.tentative : COLORS.candidate;
      strokeBox(ctx, box.x, box.y, box.width, box.height, color, box.locked ? 4 : 2, track.state === "tentative" || track.state === "coasting");
      const text = `${box.locked ? "LOCKED " : ""}#${track.track_id} ${track.class} ${Math.round(track.confidence * 100)}%`;
      label(ctx, text, Math.max(rect.x, box.x), box.y, box.locked, rect.y);
    }
    ctx.restore();
  }
  if (region) strokeBox(ctx, region.x, region.y, region.width, region.height, COLORS.region, 2, true);
  if (message) {
    ctx.font = "bold 20px system-ui, sans-serif";
    const w = ctx.measureText(message).width + 24;
    ctx.fillStyle = "rgba(0,0,0,0.75)";
    ctx.fillRect((width - w) / 2, height / 2 - 20, w, 40);
    ctx.fillStyle = "#ffffff";
    ctx.fillText(message, (width - w) / 2 + 12, height / 2 + 7);
  }
  return { boxes, rect };
}

/** Minimum touch target for a box, CSS px: small boxes are easier to hit than they look. */
const MIN_HIT_PX = 44;

/** The lockable box under (x, y), the smallest when they overlap, or null. */
export function boxAt(boxes, x, y) {
  let best = null;
  for (const box of boxes) {
    if (box.state === "tentative" || box.class === "region") continue;
    const padX = Math.max(0, (MIN_HIT_PX - box.width) / 2);
    const padY = Math.max(0, (MIN_HIT_PX - box.height) / 2);
    const inside =
      x >= box.x - padX && x <= box.x + box.width + padX && y >= box.y - padY && y <= box.y + box.height + padY;
    if (inside && (!best || box.width * box.height < best.width * best.height)) best = box;
  }
  return best;
}
