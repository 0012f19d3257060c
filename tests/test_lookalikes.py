"""Looks that mislead appearance (issue #25 item 2): two-tone textures and stickers."""

from __future__ import annotations

import numpy as np
import pytest

from rice_engine.data.lookalikes import add_sticker, two_tone_texture


def _two_sides(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of the two looks: split the image by k-means (k = 2) on colour."""
    import cv2

    cv2.setRNGSeed(0)  # k-means++ seeds from OpenCV's own random state
    px = img.reshape(-1, 3).astype(np.float32)
    _, lab, centres = cv2.kmeans(px, 2, None, (cv2.TERM_CRITERIA_MAX_ITER, 20, 0.1), 3, cv2.KMEANS_PP_CENTERS)
    return lab.ravel(), centres


@pytest.mark.parametrize("seed", range(6))
def test_two_tone_texture_has_two_contrasting_parts(seed):
    img, how = two_tone_texture(np.random.default_rng(seed), 96)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert how in ("split", "band")
    lab, centres = _two_sides(img)
    share = lab.mean()
    assert 0.05 < share < 0.95, share  # both looks cover a real part of the texture
    assert np.abs(centres[0] - centres[1]).sum() > 40, centres  # and they differ clearly


def test_two_tone_draws_both_kinds_and_is_deterministic():
    kinds = {two_tone_texture(np.random.default_rng(s), 32)[1] for s in range(20)}
    assert kinds == {"split", "band"}
    a, _ = two_tone_texture(np.random.default_rng(3), 64)
    b, _ = two_tone_texture(np.random.default_rng(3), 64)
    assert np.array_equal(a, b)


def test_stickers_cover_part_of_a_texture_and_leave_the_input_alone():
    rng = np.random.default_rng(0)
    base = np.full((120, 200, 3), 128, np.uint8)
    shares = []
    for _ in range(10):
        out = add_sticker(rng, base)
        assert out.shape == base.shape and out.dtype == np.uint8
        shares.append(float((np.abs(out.astype(int) - base).sum(axis=2) > 0).mean()))
    assert (base == 128).all()
    assert all(0.005 < s < 0.45 for s in shares), shares
