"""Static int8 quantization of a float SFace graph from :mod:`service.vision.rewrite` (the opt-in
``ACTIVEFACE_PRECISION=int8`` build; its activation ranges come from ``bench/calibrate_int8.py``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import onnx

from service.vision.rewrite import scales_as_depthwise

__all__ = ["quantize_model"]

# What the int8 build quantizes: every Conv (PRelu already rewritten into Conv/Relu/Add by
# optimize_model, per-channel scales into depthwise 1×1 Conv by scales_as_depthwise) and the Adds.
# onnxruntime fuses each DequantizeLinear → op → QuantizeLinear into QLinearConv / QLinearAdd; a Relu after a
# quantized Conv disappears into the output range. MatMulNBits already computes in int8.
_INT8_OPS = ("Conv", "Add", "Relu")


def quantize_model(
    model: onnx.ModelProto,
    *,
    ranges: Mapping[str, tuple[float, float]],
    keep_float: Sequence[str] = (),
) -> onnx.ModelProto:
    """Static int8 quantization of a float model (from :func:`optimize_model`) with known activation ranges.

    QDQ format, uint8 activations (asymmetric, per tensor) × int8 weights (symmetric, per output channel)
    with ``reduce_range`` (7-bit weights): on AVX2 without VNNI onnxruntime multiplies u8 × s8 with
    ``vpmaddubsw``, whose 16-bit pair sums saturate with full-range weights (cosine to fp32 fell to 0.94);
    s8 activations run 2.4× slower there and u8 weights no faster than fp32. ``ranges`` come from real
    aligned crops (``bench/calibrate_int8.py``), so this conversion needs no data and is deterministic.
    Nodes whose first output starts with a prefix in ``keep_float`` stay float (their inputs dequantized).

    Raises:
        ValueError: ``ranges`` lacks a tensor the quantization needs (written for another graph).
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.calibrate import TensorData, TensorsData, save_tensors_data

    prepared = scales_as_depthwise(model)
    graph = prepared.graph
    needed = {
        name for node in graph.node if node.op_type in _INT8_OPS for name in [*node.input, *node.output]
    }
    needed -= {t.name for t in graph.initializer}
    needed.discard("")
    missing = sorted(needed - set(ranges))
    if missing:
        raise ValueError(f"no calibrated range for {len(missing)} tensors, e.g. {missing[:3]}")
    excluded = [n.name for n in graph.node if any(n.output[0].startswith(p) for p in keep_float)]
    data = {
        name: TensorData(
            lowest=np.array([min(lo, 0.0)], np.float32), highest=np.array([max(hi, 0.0)], np.float32)
        )
        for name, (lo, hi) in ranges.items()
    }
    with tempfile.TemporaryDirectory(prefix="activeface-int8-") as tmp:
        work = Path(tmp)
        save_tensors_data(TensorsData(CalibrationMethod.MinMax, data), work / "ranges.json")
        onnx.save(prepared, str(work / "float.onnx"))
        quantize_static(
            str(work / "float.onnx"),
            str(work / "int8.onnx"),
            None,
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(_INT8_OPS),
            per_channel=True,
            reduce_range=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=excluded,
            calibration_cache_path=str(work / "ranges.json"),
        )
        return onnx.load(str(work / "int8.onnx"))
