"""ONNX graph conversions (service.vision.convert, service.vision.rewrite): each computes what the
graph it replaces computes."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from service.vision.convert import dequantize_model
from service.vision.models import DETECTOR, EMBEDDER, ModelSpec, convert_model, shipped_path
from service.vision.rewrite import optimize_model
from tests.conftest import P04_FIXTURE

RNG = np.random.default_rng(0)


def _run(model: onnx.ModelProto, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    return [np.asarray(v) for v in session.run(None, feeds)]


def _model(
    nodes: list[onnx.NodeProto], inits: dict[str, np.ndarray], x_shape: list[int], y_rank: int = 4
) -> onnx.ModelProto:
    y_shape = [f"y{i}" for i in range(y_rank)]  # symbolic: shape inference fills it in
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, x_shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, y_shape)],
        [numpy_helper.from_array(v, k) for k, v in inits.items()],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _f32(*shape: int, scale: float = 1.0) -> np.ndarray:
    return (RNG.standard_normal(shape) * scale).astype(np.float32)


def _ops(model: onnx.ModelProto) -> Counter[str]:
    return Counter(n.op_type for n in model.graph.node)


def _bn_inits(prefix: str, channels: int) -> dict[str, np.ndarray]:
    return {
        f"{prefix}_s": _f32(channels),
        f"{prefix}_b": _f32(channels),
        f"{prefix}_m": _f32(channels),
        f"{prefix}_v": (RNG.random(channels) + 0.5).astype(np.float32),
    }


def _bn(prefix: str, x: str, y: str) -> onnx.NodeProto:
    return helper.make_node("BatchNormalization", [x, *(f"{prefix}_{k}" for k in "sbmv")], [y], epsilon=1e-3)


@pytest.mark.parametrize("cheap", [True, False], ids=["recomputed-conv", "blocked-scales"])
def test_prelu_rewrite_matches_prelu(cheap: bool) -> None:
    # 32 channels (a multiple of the NCHWc block), slopes on both sides of 0 and some above 1 (sign flip).
    c, k = 32, 3 if cheap else 16  # 3×3×3 inputs: cheap to compute twice; 16×3×3 = 144 MACs: not
    slope = np.linspace(-0.6, 1.3, c).astype(np.float32).reshape(c, 1, 1)
    nodes = [
        helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1]),
        helper.make_node("PRelu", ["c", "slope"], ["p"]),
        helper.make_node("Conv", ["p", "dw"], ["d"], group=c, pads=[1, 1, 1, 1]),  # depthwise reader
        helper.make_node("Conv", ["p", "pw"], ["e"]),  # pointwise reader
        helper.make_node("Concat", ["d", "e"], ["y"], axis=1),
    ]
    inits = {
        "w": _f32(c, k, 3, 3),
        "b": _f32(c),
        "slope": slope,
        "dw": _f32(c, 1, 3, 3),
        "pw": _f32(16, c, 1, 1),
    }
    model = _model(nodes, inits, [2, k, 20, 20])
    optimized = optimize_model(model)
    assert "PRelu" not in _ops(optimized)
    assert (_ops(optimized)["Conv"] == 4) is cheap  # the producing conv computed twice, or not
    x = _f32(2, k, 20, 20, scale=3.0)
    np.testing.assert_allclose(_run(optimized, {"x": x})[0], _run(model, {"x": x})[0], rtol=1e-4, atol=1e-4)


def test_prelu_left_alone_when_a_flip_cannot_be_compensated() -> None:
    # A slope > 1 needs the readers to undo a sign change; a Relu reader cannot, so the PRelu stays.
    slope = np.full((16, 1, 1), 1.5, np.float32)
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"]),
        helper.make_node("PRelu", ["c", "slope"], ["p"]),
        helper.make_node("Relu", ["p"], ["y"]),
    ]
    model = _model(nodes, {"w": _f32(16, 4, 1, 1), "slope": slope}, [1, 4, 5, 5])
    optimized = optimize_model(model)
    assert _ops(optimized)["PRelu"] == 1
    x = _f32(1, 4, 5, 5)
    np.testing.assert_allclose(_run(optimized, {"x": x})[0], _run(model, {"x": x})[0], rtol=1e-6)


def test_batchnorm_folds_into_conv_gemm_and_following_gemm() -> None:
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"]),
        _bn("bn0", "c", "n0"),  # after a conv
        _bn("bn1", "n0", "n1"),  # before Flatten → Gemm
        helper.make_node("Flatten", ["n1"], ["f"]),
        helper.make_node("Gemm", ["f", "g", "gb"], ["h"], transB=1),
        _bn("bn2", "h", "y"),  # after a Gemm
    ]
    inits = {"w": _f32(8, 3, 1, 1), "g": _f32(5, 8 * 16), "gb": _f32(5)}
    for prefix, channels in (("bn0", 8), ("bn1", 8), ("bn2", 5)):
        inits |= _bn_inits(prefix, channels)
    model = _model(nodes, inits, [2, 3, 4, 4], y_rank=2)
    optimized = optimize_model(model)
    assert _ops(optimized) == Counter({"Conv": 1, "Flatten": 1, "Gemm": 1})
    x = _f32(2, 3, 4, 4)
    np.testing.assert_allclose(_run(optimized, {"x": x})[0], _run(model, {"x": x})[0], rtol=1e-4, atol=1e-5)


def test_constant_reshape_dropout_and_identity_are_folded() -> None:
    nodes = [
        helper.make_node("Constant", [], ["shape"], value=numpy_helper.from_array(np.array([4, 3, 1, 1]))),
        helper.make_node("Reshape", ["w_flat", "shape"], ["w"]),
        helper.make_node("Conv", ["x", "w"], ["c"]),
        helper.make_node("Dropout", ["c"], ["d"]),
        helper.make_node("Identity", ["d"], ["y"]),
    ]
    model = _model(nodes, {"w_flat": _f32(4, 3)}, [1, 3, 2, 2])
    optimized = optimize_model(model)
    # The graph output keeps its producer (Identity), everything before it is folded.
    assert _ops(optimized) == Counter({"Conv": 1, "Identity": 1})
    x = _f32(1, 3, 2, 2)
    np.testing.assert_allclose(_run(optimized, {"x": x})[0], _run(model, {"x": x})[0], rtol=1e-6)


def _quantized_gemm(block_size: int) -> onnx.ModelProto:
    n, k = 8, 256
    q = RNG.integers(-128, 128, (n, k)).astype(np.int8)
    scale = (RNG.random((n, -(-k // block_size))) * 0.01 + 0.001).astype(np.float32)
    zero_point = RNG.integers(-20, 20, scale.shape).astype(np.int8)
    nodes = [
        helper.make_node("DequantizeLinear", ["q", "s", "z"], ["w"], axis=1, block_size=block_size),
        helper.make_node("Gemm", ["x", "w", "b"], ["y"], transB=1),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", n])],
        [
            numpy_helper.from_array(v, name)
            for name, v in (("q", q), ("s", scale), ("z", zero_point), ("b", _f32(n)))
        ],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 21)])


def test_int8_gemm_becomes_matmul_nbits_close_to_float() -> None:
    source = _quantized_gemm(block_size=64)
    exact = dequantize_model(source)
    int8 = optimize_model(dequantize_model(source, int8_gemm=True))
    assert _ops(int8) == Counter({"MatMulNBits": 1})
    x = _f32(3, 256)
    ref, got = _run(exact, {"x": x})[0], _run(int8, {"x": x})[0]
    # Activations are quantized to int8 per block of 64: close, not equal.
    assert np.abs(got - ref).max() <= 0.02 * np.abs(ref).max()
    cosine = (got * ref).sum(1) / np.linalg.norm(got, axis=1) / np.linalg.norm(ref, axis=1)
    assert cosine.min() > 0.9999


def test_int8_gemm_needs_a_power_of_two_block() -> None:
    model = dequantize_model(_quantized_gemm(block_size=48), int8_gemm=True)
    assert _ops(model) == Counter({"Gemm": 1})


@pytest.mark.parametrize("spec", [EMBEDDER, DETECTOR], ids=lambda s: s.name)
def test_conversion_is_deterministic(spec: ModelSpec) -> None:
    source = onnx.load(str(shipped_path(spec)))
    first = convert_model(source, spec).SerializeToString(deterministic=True)
    assert convert_model(source, spec).SerializeToString(deterministic=True) == first


def _crops() -> np.ndarray:
    images = [cv2.imread(str(p)) for p in sorted(Path(P04_FIXTURE).glob("*/*.jpg"))[:6]]
    crops = [cv2.resize(im[40:260, 80:300], (112, 112)) for im in images]
    return np.ascontiguousarray(np.stack(crops).astype(np.float32)[..., ::-1].transpose(0, 3, 1, 2))


def test_sface_optimized_graph_matches_plain_conversion() -> None:
    source = onnx.load(str(shipped_path(EMBEDDER)))
    plain = dequantize_model(source, dynamic_batch=True)
    ours = convert_model(source, EMBEDDER)
    ops = _ops(ours)
    assert not {"PRelu", "Dropout", "Reshape", "Constant", "DequantizeLinear", "Gemm"} & set(ops)
    assert ops["MatMulNBits"] == 1
    # The only BatchNormalizations left are the exact per-channel scales of the PRelu rewrite (and the one
    # before the int8 fully connected layer, whose blocks a fold would break).
    eps = [
        helper.get_attribute_value(a)
        for n in ours.graph.node
        if n.op_type == "BatchNormalization"
        for a in n.attribute
        if a.name == "epsilon"
    ]
    assert eps.count(0.0) == len(eps) - 1
    x = _crops()
    ref, got = _run(plain, {"data": x})[0], _run(ours, {"data": x})[0]
    cosine = (got * ref).sum(1) / np.linalg.norm(got, axis=1) / np.linalg.norm(ref, axis=1)
    assert cosine.min() > 0.99999


def test_yunet_optimized_graph_matches_plain_conversion() -> None:
    source = onnx.load(str(shipped_path(DETECTOR)))
    plain = dequantize_model(source, dynamic_spatial=True)
    ours = convert_model(source, DETECTOR)
    x = RNG.uniform(0, 255, (1, 3, 160, 224)).astype(np.float32)
    for ref, got in zip(_run(plain, {"input": x}), _run(ours, {"input": x}), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
