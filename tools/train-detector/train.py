"""Trains seatrack's grid detector on a dataset written by `seatrack dataset`, and
exports it to ONNX (opset 17) with a reference input/output pair.

The network is a small fully convolutional grid detector (YOLO-tiny in spirit): three
stride-2 stages bring the input down by 8, then a few 3x3 layers (one dilated) widen the
receptive field and a 1x1 head predicts, per grid cell, objectness, the box centre's
offset in the cell, the box size as a fraction of the input, and class probabilities.
The head's activations (sigmoid, softmax) are part of the exported graph, so the ONNX
output is `[1, 5 + C, H/8, W/8]`, the layout `edge::vision::detect` calls
`seatrack-grid`.

JAX on the CPU, Adam written out, no framework: the model is a list of
(weight, bias) pairs, the forward pass is a dozen lines, and the same list is written
into the ONNX graph by hand with onnx.helper, so what is trained is exactly what ships.
Seeded: the same dataset and seed give the same weights.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

STRIDE = 8


# ---------------------------------------------------------------------------
# Data


def load_split(directory):
    """Images (N, 3, H, W) uint8 RGB, labels and difficult (too occluded or small to
    be required) targets: lists of (K, 5) arrays of class, cx, cy, w, h normalised to
    the image, as YOLO text labels."""
    from PIL import Image

    with open(os.path.join(directory, "dataset.json")) as f:
        meta = json.load(f)
    names = sorted(os.listdir(os.path.join(directory, "images")))
    from concurrent.futures import ThreadPoolExecutor

    def read_image(name):
        with Image.open(os.path.join(directory, "images", name)) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)

    # PNG decoding releases the GIL: threads use every core.
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        images = list(pool.map(read_image, names))
    labels = []
    difficult = []
    for name in names:
        stem = os.path.splitext(name)[0]
        labels.append(read_labels(os.path.join(directory, "labels", stem + ".txt")))
        difficult.append(read_labels(os.path.join(directory, "difficult", stem + ".txt")))
    images = np.stack(images).transpose(0, 3, 1, 2)  # N, 3, H, W uint8
    return meta, images, labels, difficult


def read_labels(path):
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                parts = line.split()
                if len(parts) == 5:
                    rows.append([float(p) for p in parts])
    return np.array(rows, dtype=np.float32).reshape(-1, 5)


def build_targets(labels, difficult, grid_h, grid_w, classes):
    """Per-cell training targets: the cell holding a box's centre is responsible for it
    (the larger box wins a shared cell). Cells holding a difficult target's centre are
    left out of the objectness loss (neither object nor background)."""
    n = len(labels)
    care = np.ones((n, grid_h, grid_w), np.float32)
    for i, rows in enumerate(difficult):
        for _, cx, cy, _, _ in rows:
            care[i, min(int(cy * grid_h), grid_h - 1), min(int(cx * grid_w), grid_w - 1)] = 0.0
    obj = np.zeros((n, grid_h, grid_w), np.float32)
    box = np.zeros((n, 4, grid_h, grid_w), np.float32)  # offset x, offset y, w, h
    cls = np.zeros((n, grid_h, grid_w), np.int32)
    area = np.zeros((n, grid_h, grid_w), np.float32)
    for i, rows in enumerate(labels):
        for c, cx, cy, w, h in rows:
            gx = min(int(cx * grid_w), grid_w - 1)
            gy = min(int(cy * grid_h), grid_h - 1)
            if w * h <= area[i, gy, gx]:
                continue
            area[i, gy, gx] = w * h
            obj[i, gy, gx] = 1.0
            box[i, :, gy, gx] = [cx * grid_w - gx, cy * grid_h - gy, max(w, 1e-4), max(h, 1e-4)]
            cls[i, gy, gx] = int(c)
            care[i, gy, gx] = 1.0
    return obj, box, cls, care


# ---------------------------------------------------------------------------
# Model: (out_channels, kernel, stride, dilation) per layer; ReLU between.


def architecture(classes):
    return [
        (16, 3, 2, 1),
        (32, 3, 2, 1),
        (64, 3, 2, 1),
        (64, 3, 1, 1),
        (64, 3, 1, 2),
        (5 + classes, 1, 1, 1),
    ]


def init_params(key, classes):
    import jax

    params = []
    in_ch = 3
    for out_ch, k, _, _ in architecture(classes):
        key, sub = jax.random.split(key)
        fan_in = in_ch * k * k
        w = jax.random.normal(sub, (k, k, in_ch, out_ch), dtype=np.float32) * np.sqrt(2.0 / fan_in)
        b = jax.numpy.zeros((out_ch,), np.float32)
        params.append((w, b))
        in_ch = out_ch
    # Start the objectness low (about 1% of cells hold an object) and the head small.
    w, b = params[-1]
    params[-1] = (w * 0.1, b.at[0].set(-4.0))
    return params


def count_params(params):
    return int(sum(np.prod(w.shape) + np.prod(b.shape) for w, b in params))


def forward_raw(params, x, classes):
    """x: N, 3, H, W (as the ONNX input). Runs in NHWC: XLA's CPU convolutions are
    fastest there."""
    import jax
    import jax.numpy as jnp

    x = x.transpose(0, 2, 3, 1)
    arch = architecture(classes)
    for i, ((w, b), (_, k, s, d)) in enumerate(zip(params, arch)):
        pad = d * (k // 2)
        x = jax.lax.conv_general_dilated(
            x, w, window_strides=(s, s), padding=[(pad, pad), (pad, pad)], rhs_dilation=(d, d),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        ) + b[None, None, None, :]
        if i < len(arch) - 1:
            x = jnp.maximum(x, 0.0)
    return x.transpose(0, 3, 1, 2)  # N, 5 + C, GH, GW raw


def activate(raw):
    """The head activations, as in the exported graph."""
    import jax
    import jax.numpy as jnp

    obj = jax.nn.sigmoid(raw[:, 0:1])
    xy = jax.nn.sigmoid(raw[:, 1:3])
    wh = jax.nn.sigmoid(raw[:, 3:5])
    cls = jax.nn.softmax(raw[:, 5:], axis=1)
    return jnp.concatenate([obj, xy, wh, cls], axis=1)


def loss_fn(params, x, obj_t, box_t, cls_t, care, classes, weights):
    import jax
    import jax.numpy as jnp

    raw = forward_raw(params, x, classes)
    n = x.shape[0]
    logit = raw[:, 0]
    # Objectness: binary cross-entropy on every cell.
    bce = jnp.maximum(logit, 0) - logit * obj_t + jnp.log1p(jnp.exp(-jnp.abs(logit)))
    pos = obj_t
    neg = (1.0 - obj_t) * care
    obj_loss = (weights["obj_pos"] * (bce * pos).sum() + weights["obj_neg"] * (bce * neg).sum()) / n
    # Box, on responsible cells: centre offset (L1) and log size (L1, scale-invariant).
    xy = jax.nn.sigmoid(raw[:, 1:3])
    wh = jax.nn.sigmoid(raw[:, 3:5])
    xy_loss = (jnp.abs(xy - box_t[:, 0:2]).sum(axis=1) * pos).sum() / n
    # Cells without an object hold size 0 in the targets: clamp before the log so they
    # give 0 * finite, not 0 * inf.
    wh_loss = (jnp.abs(jnp.log(wh + 1e-6) - jnp.log(jnp.maximum(box_t[:, 2:4], 1e-4))).sum(axis=1) * pos).sum() / n
    # Class: cross-entropy on responsible cells.
    logp = jax.nn.log_softmax(raw[:, 5:], axis=1)
    onehot = jax.nn.one_hot(cls_t, classes, axis=1)
    cls_loss = (-(logp * onehot).sum(axis=1) * pos).sum() / n
    total = obj_loss + weights["box"] * (xy_loss + wh_loss) + weights["cls"] * cls_loss
    return total, (obj_loss, xy_loss + wh_loss, cls_loss)


# ---------------------------------------------------------------------------
# Evaluation (the same decoding and NMS as edge::vision::detect)


def decode(out, conf, input_w, input_h):
    """out: (5 + C, GH, GW) activated. Returns a list of (class, score, x0, y0, x1, y1)
    in input pixels."""
    c5, gh, gw = out.shape
    obj = out[0]
    cls_p = out[5:]
    best = cls_p.argmax(axis=0)
    score = obj * cls_p.max(axis=0)
    ys, xs = np.nonzero(score >= conf)
    dets = []
    for gy, gx in zip(ys, xs):
        cx = (gx + out[1, gy, gx]) / gw * input_w
        cy = (gy + out[2, gy, gx]) / gh * input_h
        w = out[3, gy, gx] * input_w
        h = out[4, gy, gx] * input_h
        dets.append((int(best[gy, gx]), float(score[gy, gx]), cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
    return dets


def iou(a, b):
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def nms(dets, thr=0.45):
    dets = sorted(dets, key=lambda d: -d[1])
    kept = []
    for d in dets:
        if all(k[0] != d[0] or iou(k[2:], d[2:]) <= thr for k in kept):
            kept.append(d)
    return kept


def average_precision(scored, n_gt):
    """VOC-style all-point AP from (score, is_true_positive) pairs."""
    if n_gt == 0:
        return float("nan")
    if not scored:
        return 0.0
    scored = sorted(scored, key=lambda s: -s[0])
    tp = np.cumsum([1 if t else 0 for _, t in scored])
    fp = np.cumsum([0 if t else 1 for _, t in scored])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[1.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]).sum())


def evaluate(outputs, labels, difficult, classes, input_w, input_h, conf=0.01):
    """Per-class AP@0.5 and their mean. A detection on a difficult target counts
    neither as a hit nor as a false alarm (as VOC's "difficult")."""
    scored = {c: [] for c in range(classes)}
    n_gt = {c: 0 for c in range(classes)}

    def corners(rows):
        return [(int(c), (cx - w / 2) * input_w, (cy - h / 2) * input_h, (cx + w / 2) * input_w, (cy + h / 2) * input_h)
                for c, cx, cy, w, h in rows]

    for out, rows, hard in zip(outputs, labels, difficult):
        gts = corners(rows)
        hard = corners(hard)
        for g in gts:
            n_gt[g[0]] += 1
        matched = [False] * len(gts)
        for d in nms(decode(out, conf, input_w, input_h)):
            best, best_iou = -1, 0.5
            for j, g in enumerate(gts):
                if g[0] == d[0] and not matched[j]:
                    o = iou(d[2:], g[1:])
                    if o >= best_iou:
                        best, best_iou = j, o
            if best >= 0:
                matched[best] = True
            elif any(g[0] == d[0] and iou(d[2:], g[1:]) >= 0.5 for g in hard):
                continue
            scored[d[0]].append((d[1], best >= 0))
    aps = {c: average_precision(scored[c], n_gt[c]) for c in range(classes)}
    valid = [v for v in aps.values() if not np.isnan(v)]
    return (float(np.mean(valid)) if valid else 0.0), aps


# ---------------------------------------------------------------------------
# ONNX export


def export_onnx(params, classes, input_w, input_h, path, class_names, metadata):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes = []
    inits = []
    x = "images"
    arch = architecture(classes)
    for i, ((w, b), (out_ch, k, s, d)) in enumerate(zip(params, arch)):
        wn, bn = f"conv{i}.weight", f"conv{i}.bias"
        inits.append(numpy_helper.from_array(np.ascontiguousarray(np.asarray(w, np.float32).transpose(3, 2, 0, 1)), wn))
        inits.append(numpy_helper.from_array(np.asarray(b, np.float32), bn))
        pad = d * (k // 2)
        y = f"conv{i}"
        nodes.append(helper.make_node("Conv", [x, wn, bn], [y], kernel_shape=[k, k], strides=[s, s],
                                      pads=[pad, pad, pad, pad], dilations=[d, d]))
        if i < len(arch) - 1:
            nodes.append(helper.make_node("Relu", [y], [f"relu{i}"]))
            x = f"relu{i}"
        else:
            x = y
    inits.append(numpy_helper.from_array(np.array([1, 2, 2, classes], np.int64), "split_sizes"))
    nodes += [
        helper.make_node("Split", [x, "split_sizes"], ["obj_raw", "xy_raw", "wh_raw", "cls_raw"], axis=1),
        helper.make_node("Sigmoid", ["obj_raw"], ["obj"]),
        helper.make_node("Sigmoid", ["xy_raw"], ["xy"]),
        helper.make_node("Sigmoid", ["wh_raw"], ["wh"]),
        helper.make_node("Softmax", ["cls_raw"], ["cls"], axis=1),
        helper.make_node("Concat", ["obj", "xy", "wh", "cls"], ["output"], axis=1),
    ]
    gh, gw = input_h // STRIDE, input_w // STRIDE
    graph = helper.make_graph(
        nodes, "seatrack_grid_detector",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, input_h, input_w])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 5 + classes, gh, gw])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="seatrack train-detector")
    model.ir_version = 8
    model.doc_string = "seatrack grid detector: output [1, 5+C, H/8, W/8] = objectness, cell offset x/y, w/h of input, class softmax"
    meta = dict(metadata)
    meta["names"] = json.dumps(class_names)
    meta["layout"] = "seatrack-grid"
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, path)


# ---------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", required=True, help="dataset folder written by `seatrack dataset`")
    ap.add_argument("--val", required=True, help="held-out dataset folder")
    ap.add_argument("--out", required=True, help="model path to write, e.g. models/seatrack-det.onnx")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--crop", type=int, nargs=2, default=[160, 120], metavar=("W", "H"),
                    help="train on grid-aligned random crops of this size (the network is fully "
                         "convolutional; a quarter of the pixels is a quarter of the cost)")
    ap.add_argument("--command", default="", help="the command line recorded in the model card")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    t_start = time.time()
    meta, train_x, train_labels, train_difficult = load_split(args.train)
    vmeta, val_x, val_labels, val_difficult = load_split(args.val)
    class_names = meta["classes"]
    classes = len(class_names)
    input_h, input_w = train_x.shape[2], train_x.shape[3]
    if input_h % STRIDE or input_w % STRIDE:
        sys.exit(f"input {input_w}x{input_h} must be a multiple of {STRIDE}")
    gh, gw = input_h // STRIDE, input_w // STRIDE
    obj_t, box_t, cls_t, care_t = build_targets(train_labels, train_difficult, gh, gw, classes)
    crop_gw = max(1, min(gw, args.crop[0] // STRIDE))
    crop_gh = max(1, min(gh, args.crop[1] // STRIDE))
    print(f"data: {len(train_x)} train / {len(val_x)} val images {input_w}x{input_h}, classes {class_names}, "
          f"{int(obj_t.sum())} train objects, loaded in {time.time() - t_start:.1f}s", flush=True)

    key = jax.random.PRNGKey(args.seed)
    params = init_params(key, classes)
    print(f"model: {count_params(params)} parameters, grid {gw}x{gh}", flush=True)
    weights = {"obj_pos": 1.0, "obj_neg": 0.5, "box": 2.0, "cls": 1.0}

    # Adam, written out; cosine learning-rate decay with a short warm-up.
    m = [(jnp.zeros_like(w), jnp.zeros_like(b)) for w, b in params]
    v = [(jnp.zeros_like(w), jnp.zeros_like(b)) for w, b in params]
    b1, b2, eps = 0.9, 0.999, 1e-8

    @jax.jit
    def step(params, m, v, t, lr, x, o, bx, c, k):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, x, o, bx, c, k, classes, weights)
        new_p, new_m, new_v = [], [], []
        for (w, b), (gw_, gb), (mw, mb), (vw, vb) in zip(params, grads, m, v):
            mw, mb = b1 * mw + (1 - b1) * gw_, b1 * mb + (1 - b1) * gb
            vw, vb = b2 * vw + (1 - b2) * gw_ ** 2, b2 * vb + (1 - b2) * gb ** 2
            corr = jnp.sqrt(1 - b2 ** t) / (1 - b1 ** t)
            w = w - lr * corr * mw / (jnp.sqrt(vw) + eps)
            b = b - lr * corr * mb / (jnp.sqrt(vb) + eps)
            new_p.append((w, b)); new_m.append((mw, mb)); new_v.append((vw, vb))
        return new_p, new_m, new_v, loss, parts

    predict = jax.jit(lambda p, x: activate(forward_raw(p, x, classes)))

    rng = np.random.default_rng(args.seed)
    n = len(train_x)
    order = rng.permutation(n)
    cursor = 0
    t_train = time.time()
    running = None
    for it in range(1, args.steps + 1):
        if cursor + args.batch > n:
            order = rng.permutation(n)
            cursor = 0
        idx = np.sort(order[cursor:cursor + args.batch])
        cursor += args.batch
        # One grid-aligned crop per batch: targets are per cell, so they crop exactly
        # (sizes stay fractions of the full input, which is what the exported model reads).
        gx0 = int(rng.integers(0, gw - crop_gw + 1))
        gy0 = int(rng.integers(0, gh - crop_gh + 1))
        ys = slice(gy0 * STRIDE, (gy0 + crop_gh) * STRIDE)
        xs = slice(gx0 * STRIDE, (gx0 + crop_gw) * STRIDE)
        x = train_x[idx][:, :, ys, xs].astype(np.float32) / 255.0
        gys, gxs = slice(gy0, gy0 + crop_gh), slice(gx0, gx0 + crop_gw)
        o, bx, c = obj_t[idx][:, gys, gxs], box_t[idx][:, :, gys, gxs].copy(), cls_t[idx][:, gys, gxs]
        k = care_t[idx][:, gys, gxs]
        # Horizontal flip of half the batch: the sea has no left and right.
        flip = rng.random(len(idx)) < 0.5
        if flip.any():
            x[flip] = x[flip][..., ::-1]
            o = o.copy(); c = c.copy()
            o[flip] = o[flip][..., ::-1]
            c[flip] = c[flip][..., ::-1]
            k[flip] = k[flip][..., ::-1]
            bx[flip] = bx[flip][..., ::-1]
            bx[flip, 0] = np.where(o[flip] > 0, 1.0 - bx[flip, 0], 0.0)
        warm = min(1.0, it / 100)
        lr = args.lr * warm * 0.5 * (1 + np.cos(np.pi * it / args.steps))
        params, m, v, loss, parts = step(params, m, v, float(it), float(lr), x, o, bx, c, k)
        loss = float(loss)
        running = loss if running is None else 0.98 * running + 0.02 * loss
        if it % 100 == 0 or it == args.steps:
            rate = it / (time.time() - t_train)
            eta = (args.steps - it) / max(rate, 1e-9)
            po, pb, pc = (float(p) for p in parts)
            print(f"step {it:5d}/{args.steps}  loss {running:.3f} (obj {po:.3f} box {pb:.3f} cls {pc:.3f})  "
                  f"lr {lr:.2e}  {rate:.1f} it/s  eta {eta:.0f}s", flush=True)
    train_s = time.time() - t_train

    outputs = []
    for i in range(0, len(val_x), 64):
        outputs.append(np.asarray(predict(params, val_x[i:i + 64].astype(np.float32) / 255.0)))
    outputs = np.concatenate(outputs)
    map50, aps = evaluate(outputs, val_labels, val_difficult, classes, input_w, input_h)
    print(f"validation ({len(val_x)} held-out images): mAP@0.5 {map50:.3f}", flush=True)
    for c, name in enumerate(class_names):
        print(f"  {name:10s} AP@0.5 {aps[c]:.3f}", flush=True)

    # Export, then check the ONNX graph against JAX on a validation image.
    out_dir = os.path.dirname(os.path.abspath(args.out))
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.splitext(args.out)[0]
    metadata = {"input_width": input_w, "input_height": input_h, "stride": STRIDE, "seed": args.seed,
                "steps": args.steps, "train_images": len(train_x), "dataset_seed": meta.get("seed"),
                "val_map50": round(map50, 4)}
    export_onnx(params, classes, input_w, input_h, args.out, class_names, metadata)
    with open(stem + ".names", "w") as f:
        f.write("\n".join(class_names) + "\n")

    import onnxruntime as ort
    from PIL import Image

    ref_index = 0
    ref_img = val_x[ref_index].transpose(1, 2, 0)  # H, W, 3 RGB
    Image.fromarray(ref_img).save(stem + ".ref.png")
    ref_x = (val_x[ref_index:ref_index + 1].astype(np.float32) / 255.0)
    jax_out = np.asarray(predict(params, ref_x))
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(args.out, so, providers=["CPUExecutionProvider"])
    ort_out = sess.run(None, {"images": ref_x})[0]
    diff = float(np.abs(ort_out - jax_out).max())
    print(f"onnx export checked against jax: max |diff| {diff:.2e}", flush=True)
    if diff > 1e-4:
        sys.exit(f"exported graph disagrees with the trained model (max diff {diff})")
    with open(stem + ".ref.json", "w") as f:
        json.dump({
            "input_png": os.path.basename(stem + ".ref.png"),
            "input": "the PNG's RGB pixels / 255, NCHW [1, 3, H, W]",
            "output_shape": list(ort_out.shape),
            "output": [round(float(v), 7) for v in ort_out.ravel()],
            "produced_by": "onnxruntime (python) on the exported graph; matches jax to %.1e" % diff,
        }, f)
    report = {
        "map50": map50,
        "per_class": {name: {"ap50": aps[c]} for c, name in enumerate(class_names)},
        "parameters": count_params(params),
        "train_seconds": round(train_s, 1),
        "steps": args.steps,
        "batch": args.batch,
        "seed": args.seed,
        "input": [input_w, input_h],
        "train_images": len(train_x),
        "val_images": len(val_x),
        "train_dataset": meta,
        "val_dataset": vmeta,
        "command": args.command,
    }
    with open(stem + ".train.json", "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes), {stem}.names, {stem}.ref.png, "
          f"{stem}.ref.json, {stem}.train.json; trained in {train_s:.0f}s, total {time.time() - t_start:.0f}s",
          flush=True)


if __name__ == "__main__":
    main()
