"""Tiny ONNX graphs built with onnx.helper, for the detection tests (no training, known answers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from processing.model_contract import ModelContract

W, H = 32, 24  # working size of the test models


def _save(graph: onnx.GraphProto, path: Path, props: dict[str, str] | None) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if props:
        helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def probability_contract(**kw: object) -> ModelContract:
    base: dict[str, object] = dict(
        width=W, height=H, channels="RGB", mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), layout="NCHW",
        output="probability", resize="resize", threshold=0.5, min_instance_px=2, name="red-is-stock",
    )  # fmt: skip
    base.update(kw)
    return ModelContract(**base)  # type: ignore[arg-type]


def red_probability_model(path: Path, props: dict[str, str] | None = None, *, size: tuple[int, int] = (W, H),
                          channels: int = 3, out_rank: int = 4, ramp: bool = False) -> Path:  # fmt: skip
    """prob = sigmoid(40 * (R - 0.5)) on NCHW input scaled to 0..1: red pixels are stock. ``ramp``: times
    x / (w - 1), a model that is not mirror-symmetric."""
    w, h = size
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["n", channels, h, w])
    out_shape: list[str | int | None] = ["n", 1, h, w] if out_rank == 4 else ["n", w * h]
    y = helper.make_tensor_value_info("prob", TensorProto.FLOAT, out_shape)
    inits = [
        numpy_helper.from_array(np.array([0], np.int64), "starts"),
        numpy_helper.from_array(np.array([1], np.int64), "ends"),
        numpy_helper.from_array(np.array([1], np.int64), "axes"),
        numpy_helper.from_array(np.array(0.5, np.float32), "half"),
        numpy_helper.from_array(np.array(40.0, np.float32), "gain"),
    ]
    last = "prob4" if out_rank != 4 else "prob"
    nodes = [
        helper.make_node("Slice", ["image", "starts", "ends", "axes"], ["red"]),
        helper.make_node("Sub", ["red", "half"], ["centred"]),
        helper.make_node("Mul", ["centred", "gain"], ["logit"]),
        helper.make_node("Sigmoid", ["logit"], ["sig" if ramp else last]),
    ]
    if ramp:
        ramp_x = np.broadcast_to(np.linspace(0.0, 1.0, w, dtype=np.float32), (1, 1, h, w)).copy()
        inits.append(numpy_helper.from_array(ramp_x, "ramp"))
        nodes.append(helper.make_node("Mul", ["sig", "ramp"], [last]))
    if out_rank != 4:
        inits.append(numpy_helper.from_array(np.array([0, -1], np.int64), "flat"))
        nodes.append(helper.make_node("Reshape", ["prob4", "flat"], ["prob"]))
    graph = helper.make_graph(nodes, "red", [x], [y], initializer=inits)
    props = probability_contract(width=w, height=h).to_metadata() if props is None else props
    return _save(graph, path, props)


def red_green_grouping_model(path: Path) -> Path:
    """Probability from red (as above), centre heatmap = the green channel, offsets all zero: stock
    pixels join the nearest green peak."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["n", 3, H, W])
    outs = [
        helper.make_tensor_value_info("prob", TensorProto.FLOAT, ["n", 1, H, W]),
        helper.make_tensor_value_info("center", TensorProto.FLOAT, ["n", 1, H, W]),
        helper.make_tensor_value_info("offset", TensorProto.FLOAT, ["n", 2, H, W]),
    ]
    arr = {
        "r0": [0], "r1": [1], "g1": [2], "o2": [2], "axes": [1],
    }  # fmt: skip
    inits = [numpy_helper.from_array(np.array(v, np.int64), k) for k, v in arr.items()]
    inits += [
        numpy_helper.from_array(np.array(0.5, np.float32), "half"),
        numpy_helper.from_array(np.array(40.0, np.float32), "gain"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
    ]
    nodes = [
        helper.make_node("Slice", ["image", "r0", "r1", "axes"], ["red"]),
        helper.make_node("Sub", ["red", "half"], ["centred"]),
        helper.make_node("Mul", ["centred", "gain"], ["logit"]),
        helper.make_node("Sigmoid", ["logit"], ["prob"]),
        helper.make_node("Slice", ["image", "r1", "g1", "axes"], ["center"]),
        helper.make_node("Slice", ["image", "r0", "o2", "axes"], ["two"]),
        helper.make_node("Mul", ["two", "zero"], ["offset"]),
    ]
    graph = helper.make_graph(nodes, "grouping", [x], outs, initializer=inits)
    contract = probability_contract(center_output="center", offset_output="offset", center_threshold=0.5,
                                    center_nms_px=3, name="red-green")  # fmt: skip
    return _save(graph, path, contract.to_metadata())


def channel_instances_model(path: Path, scores: tuple[float, float, float] = (0.9, 0.3, 0.7)) -> Path:
    """Instance model: each input channel (R, G, B) is one instance mask; fixed scores per channel."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, H, W])
    masks = helper.make_tensor_value_info("masks", TensorProto.FLOAT, ["k", 1, H, W])
    sc = helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["k"])
    inits = [numpy_helper.from_array(np.array(scores, np.float32), "score_values")]
    nodes = [
        helper.make_node("Transpose", ["image"], ["masks"], perm=[1, 0, 2, 3]),
        helper.make_node("Identity", ["score_values"], ["scores"]),
    ]
    graph = helper.make_graph(nodes, "channels", [x], [masks, sc], initializer=inits)
    contract = ModelContract(
        width=W, height=H, channels="RGB", mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), layout="NCHW",
        output="instances", resize="resize", score_threshold=0.5, mask_threshold=0.5, name="channels",
    )  # fmt: skip
    return _save(graph, path, contract.to_metadata())


def bare_model(path: Path) -> Path:
    """A valid ONNX model with no metadata at all."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["n", 3, H, W])
    y = helper.make_tensor_value_info("prob", TensorProto.FLOAT, ["n", 3, H, W])
    graph = helper.make_graph([helper.make_node("Sigmoid", ["image"], ["prob"])], "bare", [x], [y])
    return _save(graph, path, None)


def red_blobs(width: int, height: int, boxes: list[tuple[int, int, int, int]]) -> np.ndarray:
    """RGB uint8 image, dark green background, red boxes (x, y, w, h)."""
    img = np.zeros((height, width, 3), np.uint8)
    img[..., 1] = 60
    for x, y, w, h in boxes:
        img[y : y + h, x : x + w] = (230, 20, 20)
    return img
