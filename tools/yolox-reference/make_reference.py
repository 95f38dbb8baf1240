#!/usr/bin/env python3
"""Makes the YOLOX-Nano reference pair beside the model, once, with onnxruntime.

    python3 -m venv /tmp/yolox-ref && /tmp/yolox-ref/bin/pip install -r tools/yolox-reference/requirements.txt
    /tmp/yolox-ref/bin/python tools/yolox-reference/make_reference.py

Writes, next to models/yolox-nano.onnx:
  yolox-nano.ref.source.png  the scene: scikit-image's `astronaut` (NASA photograph of
                             Eileen Collins, public domain), its top 512x384 cut out
  yolox-nano.ref.png         that scene letterboxed as YOLOX's own `preproc` does it:
                             cv2.resize INTER_LINEAR by r = min(416/h, 416/w) to
                             int(w*r) x int(h*r), placed top-left on grey 114, 416x416
  yolox-nano.ref.out.f32     onnxruntime's raw output for yolox-nano.ref.png (BGR,
                             0-255, NCHW, no normalisation): float32 little-endian,
                             shape [1, 3549, 85]
  yolox-nano.ref.json        the shapes, and the detections decoded from that output
                             the way the YOLOX repository's demo does it
                             (demo_postprocess: grids of strides 8/16/32; score =
                             objectness x class; then per-class NMS at IoU 0.45),
                             in input pixels and in the source image's pixels
The Rust tests (tests/it/yolox_model.rs) check `ort`'s output, seatrack's decoder
and its letterbox against these.
"""
import json
import os
import sys

import cv2
import numpy as np
import onnxruntime as ort
import skimage.data

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
MODEL = os.path.join(ROOT, "models", "yolox-nano.onnx")
SIZE = 416
STRIDES = (8, 16, 32)
SCORE_THRESHOLD = 0.05
NMS_IOU = 0.45


def letterbox_top_left(bgr):
    h, w = bgr.shape[:2]
    r = min(SIZE / h, SIZE / w)
    resized = cv2.resize(bgr, (int(w * r), int(h * r)), interpolation=cv2.INTER_LINEAR)
    out = np.full((SIZE, SIZE, 3), 114, np.uint8)
    out[: resized.shape[0], : resized.shape[1]] = resized
    return out, r


def decode(raw):
    """YOLOX's demo_postprocess, then boxes as x, y, w, h (input pixels)."""
    grids, strides = [], []
    for s in STRIDES:
        g_h, g_w = SIZE // s, SIZE // s
        yv, xv = np.meshgrid(np.arange(g_h), np.arange(g_w), indexing="ij")
        grids.append(np.stack((xv, yv), 2).reshape(-1, 2))
        strides.append(np.full((g_h * g_w, 1), s))
    grids = np.concatenate(grids).astype(np.float32)
    strides = np.concatenate(strides).astype(np.float32)
    o = raw[0].astype(np.float64)
    cxcy = (o[:, :2] + grids) * strides
    wh = np.exp(o[:, 2:4]) * strides
    cls = o[:, 5:].argmax(1)
    score = o[:, 4] * o[:, 5:].max(1)
    keep = score >= SCORE_THRESHOLD
    boxes = np.concatenate([cxcy - wh / 2, wh], 1)[keep]
    return boxes, score[keep], cls[keep]


def iou(a, b):
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def nms_per_class(boxes, scores, classes):
    kept = []
    for i in np.argsort(-scores, kind="stable"):
        if not any(classes[k] == classes[i] and iou(boxes[k], boxes[i]) > NMS_IOU for k in kept):
            kept.append(i)
    return kept


def main():
    names = [l.strip() for l in open(os.path.join(ROOT, "models", "yolox-nano.names")) if l.strip() and not l.startswith("#")]
    rgb = skimage.data.astronaut()[:384, :512]
    source = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    boxed, r = letterbox_top_left(source)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(MODEL, options)
    tensor = boxed.transpose(2, 0, 1)[None].astype(np.float32)  # BGR, 0-255
    raw = session.run(None, {"images": tensor})[0]
    assert raw.shape == (1, 3549, 85), raw.shape
    boxes, scores, classes = decode(raw)
    kept = nms_per_class(boxes, scores, classes)
    detections = []
    for i in kept:
        b = boxes[i]
        detections.append(
            {
                "class": names[classes[i]],
                "class_id": int(classes[i]),
                "score": round(float(scores[i]), 6),
                "box_in_input": [round(float(v), 4) for v in b],
                "box_in_source": [round(float(v / r), 4) for v in b],
            }
        )
    out = os.path.join(ROOT, "models", "yolox-nano")
    cv2.imwrite(out + ".ref.source.png", source)
    cv2.imwrite(out + ".ref.png", boxed)
    raw.astype("<f4").tofile(out + ".ref.out.f32")
    meta = {
        "model": "yolox-nano.onnx",
        "source_png": "yolox-nano.ref.source.png",
        "input_png": "yolox-nano.ref.png",
        "input": "the input PNG's BGR pixels 0-255 as float32, NCHW [1, 3, 416, 416]",
        "letterbox_scale": r,
        "output_file": "yolox-nano.ref.out.f32",
        "output_shape": list(raw.shape),
        "output_dtype": "float32 little-endian",
        "onnxruntime": ort.__version__,
        "score_threshold": SCORE_THRESHOLD,
        "nms_iou": NMS_IOU,
        "nms": "per class",
        "detections": detections,
    }
    with open(out + ".ref.json", "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    for d in detections:
        print(d["class"], d["score"], d["box_in_source"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
