"""The degradation suite: names, shapes, determinism and what each change does to a real frame."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evaluation.degradations import DEGRADATIONS, NAMES, Box
from tests.conftest import fixture_image

EXPECTED = (
    "clean",
    "grey",
    "tight_crop",
    "low_res",
    "blur",
    "jpeg30",
    "gamma",
    "noise",
    "roll",
    "grey_tight",
)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    image = cv2.imread(str(fixture_image("person01146+0+0.jpg")), cv2.IMREAD_COLOR)
    assert image is not None
    return image


# From the fixture manifest: centre (148, 138), 120 × 121 px.
FACE_BOX: Box = (88.0, 77.5, 120.0, 121.0)


def test_names_are_the_contract() -> None:
    assert NAMES == EXPECTED
    assert tuple(DEGRADATIONS) == EXPECTED
    with pytest.raises(TypeError):
        DEGRADATIONS["extra"] = DEGRADATIONS["clean"]  # type: ignore[index]


@pytest.mark.parametrize("name", EXPECTED)
def test_output_is_bgr_uint8_deterministic_and_input_untouched(name: str, frame: np.ndarray) -> None:
    before = frame.copy()
    first = DEGRADATIONS[name](frame, np.random.default_rng(7), box=FACE_BOX)
    second = DEGRADATIONS[name](frame, np.random.default_rng(7), box=FACE_BOX)
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert np.array_equal(first, second)
    assert np.array_equal(frame, before)
    assert first is not frame
    # Also callable as the contract's plain (image, rng) callable.
    assert DEGRADATIONS[name](frame, np.random.default_rng(7)).dtype == np.uint8


@pytest.mark.parametrize("name", [n for n in EXPECTED if n != "clean"])
def test_every_degradation_changes_the_frame(name: str, frame: np.ndarray) -> None:
    out = DEGRADATIONS[name](frame, np.random.default_rng(1), box=FACE_BOX)
    assert out.shape != frame.shape or not np.array_equal(out, frame)


def test_clean_is_a_copy(frame: np.ndarray) -> None:
    assert np.array_equal(DEGRADATIONS["clean"](frame, np.random.default_rng(0)), frame)


def test_grey_tight_is_the_tight_crop_in_grey(frame: np.ndarray) -> None:
    out = DEGRADATIONS["grey_tight"](frame, np.random.default_rng(0), box=FACE_BOX)
    crop = DEGRADATIONS["tight_crop"](frame, np.random.default_rng(0), box=FACE_BOX)
    assert np.array_equal(out[..., 0], cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY))
    assert np.array_equal(out[..., 0], out[..., 2])


def test_grey_has_equal_channels_and_keeps_luminance(frame: np.ndarray) -> None:
    out = DEGRADATIONS["grey"](frame, np.random.default_rng(0))
    assert np.array_equal(out[..., 0], out[..., 1]) and np.array_equal(out[..., 1], out[..., 2])
    assert np.array_equal(out[..., 0], cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))


def test_tight_crop_is_the_face_square_upscaled_and_padded(frame: np.ndarray) -> None:
    out = DEGRADATIONS["tight_crop"](frame, np.random.default_rng(0), box=FACE_BOX)
    assert out.shape == (400, 400, 3)
    # The padding is black, the 200 px centre is the face crop.
    assert out[:100].max() == 0 and out[300:].max() == 0 and out[:, :100].max() == 0
    centre = out[100:300, 100:300]
    assert centre.mean() > 40
    # The centre matches the labelled face region resized directly (same pixels, up to resampling).
    x, y, w, h = (int(v) for v in FACE_BOX)
    side = max(w, h)
    cx, cy = x + w // 2, y + h // 2
    reference = cv2.resize(
        frame[cy - side // 2 : cy + side // 2, cx - side // 2 : cx + side // 2], (200, 200)
    )
    diff = np.abs(centre.astype(np.int16) - reference.astype(np.int16))
    assert float(diff.mean()) < 12.0


def test_tight_crop_without_box_uses_a_centre_crop(frame: np.ndarray) -> None:
    out = DEGRADATIONS["tight_crop"](frame, np.random.default_rng(0))
    assert out.shape == (400, 400, 3)
    h, w = frame.shape[:2]
    side = min(h, w) // 2
    reference = cv2.resize(
        frame[h // 2 - side // 2 : h // 2 + side // 2, w // 2 - side // 2 : w // 2 + side // 2],
        (200, 200),
    )
    diff = np.abs(out[100:300, 100:300].astype(np.int16) - reference.astype(np.int16))
    assert float(diff.mean()) < 12.0


def test_tight_crop_rejects_an_empty_box(frame: np.ndarray) -> None:
    with pytest.raises(ValueError, match="positive"):
        DEGRADATIONS["tight_crop"](frame, np.random.default_rng(0), box=(10.0, 10.0, 0.0, 5.0))


def test_low_res_is_four_times_smaller(frame: np.ndarray) -> None:
    out = DEGRADATIONS["low_res"](frame, np.random.default_rng(0))
    assert out.shape == (frame.shape[0] // 4, frame.shape[1] // 4, 3)
    assert abs(float(out.mean()) - float(frame.mean())) < 2.0


def test_blur_removes_high_frequencies(frame: np.ndarray) -> None:
    out = DEGRADATIONS["blur"](frame, np.random.default_rng(0))

    def sharpness(image: np.ndarray) -> float:
        return float(cv2.Laplacian(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var())

    assert sharpness(out) < 0.3 * sharpness(frame)


def test_jpeg30_is_close_but_lossy(frame: np.ndarray) -> None:
    out = DEGRADATIONS["jpeg30"](frame, np.random.default_rng(0))
    diff = np.abs(out.astype(np.int16) - frame.astype(np.int16))
    assert out.shape == frame.shape
    assert 0.5 < float(diff.mean()) < 10.0


def test_gamma_is_a_monotone_tone_curve_that_varies_with_the_seed(frame: np.ndarray) -> None:
    outs = [DEGRADATIONS["gamma"](frame, np.random.default_rng(seed)) for seed in range(6)]
    means = {round(float(o.mean()), 1) for o in outs}
    assert len(means) > 3
    # A tone curve keeps the order of grey levels: sorting the input sorts the output.
    ramp = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (1, 1, 3))
    curve = DEGRADATIONS["gamma"](ramp, np.random.default_rng(3))[0, :, 0].astype(np.int16)
    assert np.all(np.diff(curve) >= 0)


def test_noise_has_the_stated_sigma(frame: np.ndarray) -> None:
    mid = np.full((200, 200, 3), 128, dtype=np.uint8)
    out = DEGRADATIONS["noise"](mid, np.random.default_rng(0))
    residual = out.astype(np.float64) - 128.0
    assert abs(residual.mean()) < 0.5
    assert 9.0 < residual.std() < 11.0
    other = DEGRADATIONS["noise"](mid, np.random.default_rng(1))
    assert not np.array_equal(out, other)


def test_roll_rotates_by_twenty_degrees_about_the_face() -> None:
    # A bar through the face centre: after the roll its angle is ±20°.
    image = np.zeros((240, 320, 3), dtype=np.uint8)
    cv2.line(image, (60, 120), (260, 120), (255, 255, 255), 3)
    box: Box = (110.0, 70.0, 100.0, 100.0)  # centred on (160, 120)
    angles = set()
    for seed in range(8):
        out = DEGRADATIONS["roll"](image, np.random.default_rng(seed), box=box)
        assert out.shape == image.shape
        ys, xs = np.nonzero(out[..., 0] > 128)
        slope = np.polyfit(xs.astype(np.float64), ys.astype(np.float64), 1)[0]
        angle = float(np.degrees(np.arctan(slope)))
        assert abs(abs(angle) - 20.0) < 1.0
        # The centre stays in place.
        assert out[120, 160, 0] > 128
        angles.add(round(angle))
    assert len(angles) == 2  # both signs occur


def test_rejects_non_bgr_input() -> None:
    with pytest.raises(ValueError, match="uint8 BGR"):
        DEGRADATIONS["blur"](np.zeros((10, 10), dtype=np.uint8), np.random.default_rng(0))
    with pytest.raises(ValueError, match="uint8 BGR"):
        DEGRADATIONS["grey"](np.zeros((10, 10, 3), dtype=np.float32), np.random.default_rng(0))
