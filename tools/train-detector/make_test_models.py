"""Builds the tiny ONNX models the Rust detector tests load (models/testdata/).

Each model takes a [1, 3, 32, 32] float image and returns a fixed output tensor in one
of the layouts seatrack reads (plus three it must refuse), so the tests know exactly
which boxes must come out. Run through `tools/train-detector/run test-models`.
"""

import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

CLASSES = ["person", "life_ring", "buoy"]


def fixed_output_model(name, output, input_shape=(1, 3, 32, 32)):
    """out = const + 0 * mean(x): the output is `output` but still depends on the input."""
    const = numpy_helper.from_array(output.astype(np.float32), "const")
    zero = numpy_helper.from_array(np.zeros((), np.float32), "zero")
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["zeroed"]),
        helper.make_node("Add", ["const", "zeroed"], ["output"]),
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, list(input_shape))],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, list(output.shape))],
        initializer=[const, zero],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="seatrack-test")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    c = len(CLASSES)
    # YOLOv5 [1, N, 5 + C]: rows cx, cy, w, h (input px), obj, class scores.
    v5 = np.zeros((1, 4, 5 + c), np.float32)
    v5[0, 0] = [16, 8, 8, 4, 0.9, 0.1, 0.9, 0.0]    # life_ring, 0.81
    v5[0, 1] = [17, 8, 8, 4, 0.8, 0.1, 0.9, 0.0]    # the same object again: NMS removes it
    v5[0, 2] = [16, 24, 6, 6, 0.7, 1.0, 0.0, 0.0]   # person, 0.70
    v5[0, 3] = [4, 4, 2, 2, 0.1, 1.0, 0.0, 0.0]     # below threshold
    # YOLOv8 [1, 4 + C, N]: columns cx, cy, w, h, class scores.
    v8 = np.zeros((1, 4 + c, 3), np.float32)
    v8[0, :, 0] = [16, 8, 8, 4, 0.1, 0.9, 0.0]
    v8[0, :, 1] = [16, 24, 6, 6, 0.0, 0.0, 0.6]     # buoy, 0.60
    v8[0, :, 2] = [4, 4, 2, 2, 0.05, 0.0, 0.0]
    models = {
        "yolov5_3class": fixed_output_model("yolov5", v5),
        "yolov8_3class": fixed_output_model("yolov8", v8),
        "wrong_output": fixed_output_model("wrong_output", np.zeros((1, 10), np.float32)),
        "wrong_input": fixed_output_model("wrong_input", v5, input_shape=(1, 1, 32, 32)),
        # A static width of 2^32: refused, not truncated to 0 (or allocated).
        "huge_input": fixed_output_model("huge_input", v5, input_shape=(1, 3, 32, 1 << 32)),
    }
    for name, model in models.items():
        path = os.path.join(out_dir, name + ".onnx")
        onnx.save(model, path)
        with open(os.path.join(out_dir, name + ".names"), "w") as f:
            f.write("\n".join(CLASSES) + "\n")
        print(f"wrote {path} ({os.path.getsize(path)} bytes)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "models/testdata")
