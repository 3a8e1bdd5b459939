from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest

from common.errors import ModelError
from service.vision import models
from service.vision.convert import _dequantize_blocked, dequantize_model
from service.vision.models import DETECTOR, EMBEDDER, prepare_model, sha256_file
from service.vision.pipeline import VisionPipeline


def test_prepare_converts_once_and_caches(tmp_path: Path) -> None:
    path = prepare_model(EMBEDDER, cache_dir=tmp_path)
    assert path.name == f"{EMBEDDER.sha256[:16]}-v{models.CONVERTER_VERSION}-sface.onnx"
    assert path.with_suffix(".sha256").read_text() == sha256_file(path)  # the digest checked on load
    mtime = path.stat().st_mtime_ns
    again = prepare_model(EMBEDDER, cache_dir=tmp_path)
    assert again == path and again.stat().st_mtime_ns == mtime
    model = onnx.load(str(path))
    assert [i.name for i in model.graph.input] == ["data"]  # weights no longer graph inputs
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "N"
    assert not any(n.op_type in ("DequantizeLinear", "PRelu") for n in model.graph.node)


def test_converted_models_are_readable_by_other_users(tmp_path: Path) -> None:
    # The image converts as root and runs as uid 10001: the cached model and its digest must be
    # world-readable (mkstemp alone creates 0600 files).
    path = prepare_model(DETECTOR, cache_dir=tmp_path)
    for written in (path, path.with_suffix(".sha256")):
        assert written.stat().st_mode & 0o777 == 0o644


def test_conversion_is_reproducible_across_caches(tmp_path: Path) -> None:
    # Same source + converter version → same bytes, so a cache can be rebuilt or shared and still match.
    for spec in (DETECTOR, EMBEDDER):
        a = prepare_model(spec, cache_dir=tmp_path / "a")
        b = prepare_model(spec, cache_dir=tmp_path / "b")
        assert sha256_file(a) == sha256_file(b)


def test_tampered_cache_is_rebuilt(tmp_path: Path) -> None:
    path = prepare_model(DETECTOR, cache_dir=tmp_path)
    good = sha256_file(path)
    path.write_bytes(b"garbage")
    assert sha256_file(prepare_model(DETECTOR, cache_dir=tmp_path)) == good


def test_source_digest_mismatch_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = models.ModelSpec(name="x", file=EMBEDDER.file, sha256="0" * 64)
    with pytest.raises(ModelError, match="sha256"):
        prepare_model(bad, cache_dir=tmp_path)


def test_missing_source_is_a_model_error(tmp_path: Path) -> None:
    bad = models.ModelSpec(name="x", file="nope.onnx", sha256="0" * 64)
    with pytest.raises(ModelError, match="missing"):
        prepare_model(bad, cache_dir=tmp_path)


def test_blocked_dequantize_matches_definition() -> None:
    rng = np.random.default_rng(0)
    q = rng.integers(-128, 127, size=(4, 10), dtype=np.int8)
    scale = rng.random((4, 3), dtype=np.float32)  # block 4 along axis 1 → ceil(10/4) = 3 blocks
    zp = np.zeros((4, 3), dtype=np.int8)
    out = _dequantize_blocked(q, scale, zp, axis=1, block_size=4)
    expected = q.astype(np.float32) * np.repeat(scale, 4, axis=1)[:, :10]
    np.testing.assert_allclose(out, expected)
    # Per-tensor scale with a (meaningless) block size: the case onnxruntime refuses.
    per_tensor = _dequantize_blocked(
        q, np.array([0.5], np.float32), np.array([0], np.int8), axis=0, block_size=64
    )
    np.testing.assert_allclose(per_tensor, q * 0.5)


def test_dequantize_model_returns_copy() -> None:
    source = models.shipped_path(EMBEDDER)
    original = onnx.load(str(source))
    n_nodes = len(original.graph.node)
    dequantize_model(original, dynamic_batch=True)
    assert len(original.graph.node) == n_nodes


def test_int8_build_runs_int8_kernels_and_stays_close_to_fp32(
    tmp_path: Path, pipeline: VisionPipeline
) -> None:
    import cv2
    import onnxruntime as ort

    from service.vision.align import align_face
    from service.vision.embedder import SFaceEmbedder
    from tests.conftest import fixture_image

    int8_path = prepare_model(models.EMBEDDER_INT8, cache_dir=tmp_path)
    assert int8_path.name.startswith(f"{EMBEDDER.sha256[:16]}-v{models.CONVERTER_VERSION}-sface-int8-")
    ops = {n.op_type for n in onnx.load(str(int8_path)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops and "PRelu" not in ops
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(int8_path), options, providers=["CPUExecutionProvider"])
    fused = [n.op_type for n in onnx.load(str(tmp_path / "optimized.onnx")).graph.node]
    assert fused.count("QLinearConv") > 50 and "QLinearAdd" in fused  # the QDQ pairs became int8 kernels
    fp32 = pipeline.embedder
    int8 = SFaceEmbedder(int8_path, threads=1, source_digest=models.EMBEDDER_INT8.space_digest)
    assert int8.fingerprint != fp32.fingerprint  # a gallery never mixes the two precisions
    crops = []
    for name in ("person01146+0+0.jpg", "person02146+0+0.jpg", "person01246+0+0.jpg"):
        image = cv2.imread(str(fixture_image(name)))
        crops.append(align_face(image, pipeline.detector.infer(image)[0].landmarks))
    cosine = (fp32.infer(crops) * int8.infer(crops)).sum(axis=1)
    assert cosine.min() > 0.97  # bench/calibrate_int8.py reports the held-out distribution
