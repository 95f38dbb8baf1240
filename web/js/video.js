// Latest-only JPEG decoding: createImageBitmap decodes off the main thread; while one
// frame decodes, only the newest arrival waits (older waiting ones are dropped), so
// a slow tablet shows fewer, fresher frames and never builds a queue.

export class LatestFrameDecoder {
  /** `onDecoded(bitmap, meta, arrivalMs)` owns the bitmap (it must close it). */
  constructor(onDecoded) {
    this.onDecoded = onDecoded;
    this.busy = false;
    this.waiting = null;
    this.decoded = 0;
    this.dropped = 0;
    this.failed = 0;
    this.closed = false;
  }

  push(frame, arrivalMs) {
    if (this.closed) return;
    if (this.busy) {
      if (this.waiting) this.dropped += 1;
      this.waiting = { frame, arrivalMs };
      return;
    }
    this.decode(frame, arrivalMs);
  }

  async decode(frame, arrivalMs) {
    this.busy = true;
    try {
      const bitmap = await createImageBitmap(frame.jpeg);
      if (this.closed) bitmap.close();
      else {
        this.decoded += 1;
        this.onDecoded(bitmap, frame.meta, arrivalMs);
      }
    } catch {
      this.failed += 1; // a corrupt JPEG: skip it, the next one comes
    } finally {
      this.busy = false;
      const next = this.waiting;
      this.waiting = null;
      if (next && !this.closed) this.decode(next.frame, next.arrivalMs);
    }
  }

  close() {
    this.closed = true;
    this.waiting = null;
  }
}
