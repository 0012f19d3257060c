"""Load-time augmentation: TOD-style depth noise and light RGB jitter.

Applied by the training loader, never at generation, so one dataset serves with
and without noise. Every function takes a ``numpy.random.Generator``.

Depth noise (the paper's reference configuration, TOD / UOIS):
1. multiply the whole depth map by one scalar ~ Gamma(shape 1000, scale 0.001)
   (mean 1, std ≈ 0.032);
2. where depth is valid, add Gaussian noise with σ ~ U[0, 3 mm] to the point
   cloud, drawn on a (H/r)×(W/r)×3 grid with r ~ randint[12, 20) and resized
   bicubically to H×W (spatially correlated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ..types import Frame, Intrinsics


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the TOD depth augmentation."""

    gamma_shape: float = 1000.0
    gamma_scale: float = 0.001
    sigma_max: float = 0.003  # metres; σ ~ U[0, sigma_max]
    r_min: int = 12  # low-resolution factor r ~ randint[r_min, r_max)
    r_max: int = 20


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
    """bool H×W: finite, positive depth."""
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """float32 metres H×W → organized point cloud float32 H×W×3 (camera frame); invalid → 0."""
    from ..geometry import depth_to_xyz

    return depth_to_xyz(depth, intr)


def multiplicative_depth_noise(depth: np.ndarray, rng: np.random.Generator, cfg: DepthNoise = DepthNoise()) -> np.ndarray:
    """float32 H×W: the whole map times one Gamma(shape, scale) scalar; invalid pixels unchanged."""
    g = np.float32(rng.gamma(cfg.gamma_shape, cfg.gamma_scale))
    d = np.asarray(depth, dtype=np.float32)
    return np.where(valid_depth_mask(d), d * g, d).astype(np.float32)


def correlated_xyz_noise(shape: tuple[int, int], rng: np.random.Generator, cfg: DepthNoise = DepthNoise()) -> np.ndarray:
    """float32 H×W×3 Gaussian noise, σ ~ U[0, sigma_max], drawn at 1/r resolution and resized bicubically."""
    h, w = shape
    r = int(rng.integers(cfg.r_min, cfg.r_max))
    sigma = float(rng.uniform(0.0, cfg.sigma_max))
    gh, gw = max(1, int(round(h / r))), max(1, int(round(w / r)))
    grid = rng.normal(0.0, sigma, size=(gh, gw, 3)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def add_point_cloud_noise(xyz: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
                          cfg: DepthNoise = DepthNoise()) -> np.ndarray:
    """float32 H×W×3: ``xyz`` plus correlated noise where ``valid`` (bool H×W); other points unchanged."""
    noise = correlated_xyz_noise(xyz.shape[:2], rng, cfg)
    out = np.asarray(xyz, dtype=np.float32).copy()
    out[valid] += noise[valid]
    return out


def noisy_point_cloud(depth: np.ndarray, intr: Intrinsics, rng: np.random.Generator,
                      cfg: DepthNoise = DepthNoise()) -> np.ndarray:
    """Both TOD steps: depth (float32 m H×W) → noisy organized point cloud float32 H×W×3 (invalid → 0)."""
    d = multiplicative_depth_noise(depth, rng, cfg)
    valid = valid_depth_mask(d)
    return add_point_cloud_noise(backproject(d, intr), valid, rng, cfg)


def augment_frame(frame: Frame, rng: np.random.Generator, cfg: Optional[DepthNoise] = DepthNoise()) -> Frame:
    """A new Frame with a noisy point cloud (and its z as depth); ``cfg=None`` returns the frame unchanged."""
    if cfg is None:
        return frame
    if frame.depth is not None and frame.intrinsics is not None:
        xyz = noisy_point_cloud(frame.depth, frame.intrinsics, rng, cfg)
    else:
        base = frame.point_cloud()
        g = np.float32(rng.gamma(cfg.gamma_shape, cfg.gamma_scale))
        valid = np.isfinite(base).all(axis=2) & (base[..., 2] > 0)
        xyz = add_point_cloud_noise(np.where(valid[..., None], base * g, base), valid, rng, cfg)
    return Frame(rgb=frame.rgb, depth=xyz[..., 2].copy(), xyz=xyz, intrinsics=frame.intrinsics)


# --------------------------------------------------------------------------- RGB (opt-in)
@dataclass(frozen=True)
class RGBJitter:
    """Light photometric jitter; the reference trains without any (standardisation only)."""

    brightness: float = 0.15  # additive, fraction of 255: U[-b, b]
    contrast: float = 0.15  # multiplicative about the mean: U[1-c, 1+c]
    saturation: float = 0.15  # U[1-s, 1+s]
    hue_deg: float = 6.0  # U[-h, h]
    noise_std: float = 0.0  # per-pixel Gaussian noise, in grey levels


def jitter_rgb(rgb: np.ndarray, rng: np.random.Generator, cfg: RGBJitter = RGBJitter()) -> np.ndarray:
    """uint8 H×W×3 RGB → jittered uint8 H×W×3 (hue, saturation, contrast, brightness, noise)."""
    img = np.asarray(rgb, dtype=np.uint8)
    if cfg.hue_deg > 0 or cfg.saturation > 0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)  # hue 0..255
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-cfg.hue_deg, cfg.hue_deg) * 256.0 / 360.0) % 256.0
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation), 0, 255)
        img = cv2.cvtColor(np.round(hsv).astype(np.uint8), cv2.COLOR_HSV2RGB_FULL)
    out = img.astype(np.float32)
    mean = out.mean()
    out = (out - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
    out += rng.uniform(-cfg.brightness, cfg.brightness) * 255.0
    if cfg.noise_std > 0:
        out += rng.normal(0.0, cfg.noise_std, size=out.shape).astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
