"""Common RGB-D sensors: intrinsics, working range and what their depth and colour images get wrong.

Applied at generation time by the ``realistic`` synth style (``rice_engine.data.realistic``), on top of
PyBullet's ideal renders; the load-time TOD noise of ``rice_engine.data.noise`` can still be added by a
training loader.

Depth (``sensor_depth``), by sensor family:

- structured light (Kinect v1, Asus Xtion, the YCB-Video camera): the projector sits a baseline to the
  side, so background just beside a near edge is in its shadow (no depth); depth comes from disparity
  quantised in 1/8 px, so z steps grow with z²; noise σ ≈ 1.4 mm · z² (Khoshelham & Elberink 2012);
- active stereo (RealSense D435): the same occlusion band from the second imager, σ = z² · subpixel /
  (f · b) with subpixel ≈ 0.08, 1 mm depth units;
- time of flight (Azure Kinect): mixed ("flying") pixels at depth edges are invalidated, σ ≈ 1–2 mm +
  0.1 % of z, 1 mm units;

and for all of them: holes at depth discontinuities (a few pixels wide), on dark (low IR reflectance),
shiny (specular) and grazing surfaces, on thin structures, sparse speckle dropouts, spatially
correlated noise and a working range outside which depth is 0.

Colour (``sensor_rgb``): auto-exposure, white balance, vignetting, a soft illumination gradient,
optics blur (sometimes motion blur), Bayer demosaicing, shot and read noise, JPEG artefacts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Optional

import cv2
import numpy as np

from ..types import Intrinsics


@dataclass(frozen=True)
class Sensor:
    """A sensor's colour intrinsics at ``width × height`` (depth registered to colour) and depth model."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    kind: str  # structured_light | stereo | tof
    min_range: float  # m
    max_range: float  # m
    baseline: float  # m, projector/second imager offset along +x (occlusion bands)
    depth_focal: float  # px of the depth imager (disparity noise and quantisation)
    depth_unit: float  # m per stored depth step (quantisation for stereo / ToF; file unit for all)
    noise_a: float  # σ(z) = noise_a + noise_b · z + noise_c · z²  (metres)
    noise_b: float
    noise_c: float
    principal_jitter: float = 4.0  # px: units differ in calibration
    focal_jitter: float = 0.015  # relative

    def intrinsics(self, width: int, height: int, rng: Optional[np.random.Generator] = None) -> Intrinsics:
        """Intrinsics scaled to ``width × height``; jittered like another unit of the model when ``rng`` is given."""
        sx, sy = width / self.width, height / self.height
        fx, fy, cx, cy = self.fx, self.fy, self.cx, self.cy
        if rng is not None:
            s = 1.0 + rng.uniform(-self.focal_jitter, self.focal_jitter)
            fx, fy = fx * s, fy * s * (1.0 + rng.normal(0, 0.15 * self.focal_jitter))
            cx += rng.uniform(-self.principal_jitter, self.principal_jitter)
            cy += rng.uniform(-self.principal_jitter, self.principal_jitter)
        return Intrinsics(float(fx * sx), float(fy * sy), float(cx * sx), float(cy * sy))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


SENSORS: dict[str, Sensor] = {
    # colour stream 640×480 (depth aligned to colour); D4xx stereo: 50 mm baseline, depth imager f ≈ 385 px at 640
    "realsense_d435": Sensor("realsense_d435", 640, 480, 615.0, 615.0, 321.0, 242.0, "stereo", 0.28, 3.0, 0.050,
                             385.0, 0.001, 0.0005, 0.0, 0.08 / (385.0 * 0.050)),
    # Kinect v1 / Xtion: 75 mm projector baseline, IR camera f ≈ 580 px, disparity in 1/8 px
    "kinect_v1": Sensor("kinect_v1", 640, 480, 525.0, 525.0, 319.5, 239.5, "structured_light", 0.5, 4.0, 0.075,
                        580.0, 0.001, 0.0, 0.0, 1.425e-3),
    "asus_xtion": Sensor("asus_xtion", 640, 480, 570.3, 570.3, 319.5, 239.5, "structured_light", 0.5, 3.5, 0.075,
                         570.3, 0.001, 0.0, 0.0, 1.425e-3),
    # Azure Kinect NFOV unbinned depth (640×576, f ≈ 504 px), centre 640×480 crop
    "azure_kinect": Sensor("azure_kinect", 640, 480, 504.0, 504.0, 320.0, 240.0, "tof", 0.25, 3.8, 0.0,
                           504.0, 0.001, 0.0012, 0.001, 0.0),
    # the YCB-Video camera (an Xtion-class structured-light sensor), its published colour intrinsics
    "ycbv_camera": Sensor("ycbv_camera", 640, 480, 1066.778, 1067.487, 312.9869, 241.3109, "structured_light", 0.5,
                          3.0, 0.075, 580.0, 0.0001, 0.0, 0.0, 1.425e-3, principal_jitter=0.0, focal_jitter=0.0),
}
SENSOR_WEIGHTS = {"realsense_d435": 0.3, "kinect_v1": 0.12, "asus_xtion": 0.13, "azure_kinect": 0.2, "ycbv_camera": 0.25}


def projection_matrix(intr: Intrinsics, width: int, height: int, near: float, far: float) -> list[float]:
    """Column-major OpenGL projection that makes PyBullet's TinyRenderer render exactly the pinhole
    camera ``intr`` (pixel-index principal point).

    With ``computeProjectionMatrixFOV`` TinyRenderer's principal point is (W/2, H/2 − 1) (see
    ``rice_engine.data.synth``); the off-centre terms below move it to (cx, cy) (checked against
    silhouettes of small spheres to ~0.1 px and by back-projecting a tilted plane).
    """
    a = 1.0 - 2.0 * intr.cx / width
    b = 2.0 * (intr.cy + 1.0) / height - 1.0
    m = np.array([[2 * intr.fx / width, 0, a, 0], [0, 2 * intr.fy / height, b, 0],
                  [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)], [0, 0, -1, 0]], np.float64)
    return m.T.reshape(-1).tolist()


# --------------------------------------------------------------------------- depth
def _normals_from_depth(z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """float32 H×W×3 unit normals (camera frame) of the surface in z (metres); 0 where undefined."""
    from ..geometry import depth_to_xyz

    xyz = depth_to_xyz(z, intr)
    dx = np.zeros_like(xyz)
    dy = np.zeros_like(xyz)
    dx[:, 1:-1] = xyz[:, 2:] - xyz[:, :-2]
    dy[1:-1] = xyz[2:] - xyz[:-2]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=2, keepdims=True)
    return np.where(nn > 1e-12, n / np.maximum(nn, 1e-12), 0.0).astype(np.float32)


def _smooth_field(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """float32 H×W, roughly N(0, 1) noise correlated over ``cell`` px."""
    gh, gw = max(2, int(round(h / cell))), max(2, int(round(w / cell)))
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def occlusion_shadow(z: np.ndarray, focal: float, baseline: float, max_shift: int = 64) -> np.ndarray:
    """bool H×W: pixels the projector (or second imager), ``baseline`` m to the +x side, cannot see.

    A pixel at column u with depth z is shadowed if a nearer pixel at u + k (k ≥ 1, towards the
    projector) has a disparity larger by more than k px: its ray to the projector passes behind it.
    """
    h, w = z.shape
    valid = z > 0
    disp = np.where(valid, focal * baseline / np.maximum(z, 1e-6), 0.0).astype(np.float32)
    shadow = np.zeros((h, w), bool)
    kmax = int(min(max_shift, w - 1, math.ceil(float(disp.max()) if disp.size else 0)))
    for k in range(1, kmax + 1):
        nb = np.zeros_like(disp)
        nb[:, :-k] = disp[:, k:]
        shadow |= valid & (nb - k > disp + 0.5)
    return shadow


def sensor_depth(z: np.ndarray, sensor: Sensor, intr: Intrinsics, rng: np.random.Generator,
                 seg: Optional[np.ndarray] = None, rgb: Optional[np.ndarray] = None,
                 shiny_mask: Optional[np.ndarray] = None, strength: float = 1.0) -> tuple[np.ndarray, dict[str, float]]:
    """Ideal z-depth float32 H×W (0 = nothing) → (sensor-like depth float32 H×W, 0 = hole; hole statistics).

    ``seg`` (int H×W, body id per pixel) finds thin structures; ``rgb`` (uint8 H×W×3, the rendered
    colour before sensor effects) finds dark surfaces; ``shiny_mask`` (bool H×W) marks specular ones.
    ``strength`` scales hole probabilities (0 = no holes).
    """
    h, w = z.shape
    z = np.asarray(z, np.float32)
    valid = z > 0
    holes = np.zeros((h, w), bool)
    stats: dict[str, float] = {}

    def add(name: str, m: np.ndarray) -> None:
        stats[name] = float((m & valid & ~holes).mean())
        holes[...] |= m

    # depth discontinuities: invalid bands a few px wide (stereo matching / ToF mixed pixels)
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
    jump = valid & ((zmax - zmin) > 0.02 + 0.02 * z)
    width = int(rng.integers(1, 4)) if sensor.kind != "tof" else int(rng.integers(1, 3))
    edge = cv2.dilate(jump.astype(np.uint8), np.ones((width, width), np.uint8)) > 0
    keep = rng.random((h, w)) < 0.15 * (1 - strength)
    add("edges", edge & ~keep)
    # projector / second imager occlusion: the background beside a near edge
    if sensor.baseline > 0:
        add("shadow", occlusion_shadow(z, sensor.depth_focal, sensor.baseline))
    # grazing angles
    n = _normals_from_depth(z, intr)
    from ..geometry import depth_to_xyz

    ray = depth_to_xyz(np.where(valid, z, 1.0).astype(np.float32), intr)
    ray /= np.maximum(np.linalg.norm(ray, axis=2, keepdims=True), 1e-9)
    cos_inc = np.abs((n * ray).sum(axis=2))
    graze = valid & (cos_inc < rng.uniform(0.12, 0.25)) & (np.abs(n).sum(axis=2) > 0)
    add("grazing", graze & (rng.random((h, w)) < 0.8 * strength))
    # dark surfaces return little IR: blobs of holes where the albedo is dark
    if rgb is not None:
        luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        dark_t = rng.uniform(25, 50)
        p_dark = np.clip((dark_t - luma) / dark_t, 0, 1) * rng.uniform(0.4, 0.9) * strength
        blob = _smooth_field(rng, h, w, 6.0)
        add("dark", valid & (p_dark > 0) & (blob < (p_dark * 3 - 1.5) + 0.5 * rng.standard_normal((h, w))))
    # shiny surfaces: specular patches facing the camera, and scattered dropouts
    if shiny_mask is not None and shiny_mask.any():
        facing = cos_inc > rng.uniform(0.9, 0.98)  # the specular highlight saturates the IR image
        blob = _smooth_field(rng, h, w, 10.0)
        add("shiny", shiny_mask & valid & ((facing & (blob > 0.0)) | (blob > 2.0 - 0.4 * strength)))
    # thin structures vanish (a morphological opening per object)
    if seg is not None:
        thin = np.zeros((h, w), bool)
        k = np.ones((3, 3), np.uint8)
        for b in np.unique(seg[seg >= 0]):
            m = (seg == b).astype(np.uint8)
            thin |= (m > 0) & (cv2.morphologyEx(m, cv2.MORPH_OPEN, k) == 0)
        add("thin", thin & (rng.random((h, w)) < 0.9 * strength))
    # sparse speckle dropouts
    speck = (_smooth_field(rng, h, w, 2.5) > rng.uniform(2.8, 3.6)) & (rng.random((h, w)) < strength)
    add("speckle", speck)
    # noise: distance-dependent σ(z), partly spatially correlated, partly per pixel
    sigma = sensor.noise_a + sensor.noise_b * z + sensor.noise_c * z * z
    corr = _smooth_field(rng, h, w, float(rng.uniform(4, 12)))
    white = rng.standard_normal((h, w)).astype(np.float32)
    mix = float(rng.uniform(0.3, 0.7))
    out = z + sigma * (mix * corr + math.sqrt(1 - mix * mix) * white) * float(rng.uniform(0.7, 1.3))
    # quantisation: disparity steps (1/8 px) for structured light, the depth unit otherwise
    if sensor.kind == "structured_light":
        fb = sensor.depth_focal * sensor.baseline
        d = np.round(fb / np.maximum(out, 1e-3) * 8.0) / 8.0
        out = np.where(d > 0, fb / np.maximum(d, 1e-6), 0.0)
    out = np.round(out / sensor.depth_unit) * sensor.depth_unit
    rng_out = valid & ~holes & ((out < sensor.min_range) | (out > sensor.max_range))  # the measured depth
    add("range", rng_out)
    out = np.where(valid & ~holes, out, 0.0).astype(np.float32)
    stats["holes_total"] = float((valid & holes).mean())
    return out, stats


# --------------------------------------------------------------------------- colour
def sensor_rgb(rgb: np.ndarray, rng: np.random.Generator, exposure_target: tuple[float, float] = (180.0, 240.0)
               ) -> tuple[np.ndarray, dict[str, Any]]:
    """Rendered uint8 H×W×3 RGB → camera-like uint8 H×W×3 RGB and the effect parameters used."""
    h, w = rgb.shape[:2]
    img = rgb.astype(np.float32)
    info: dict[str, Any] = {}
    # white balance and a soft illumination gradient / vignetting
    wb = np.clip(rng.normal(1.0, 0.05, 3), 0.85, 1.15).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    vig = float(rng.uniform(0.0, 0.3))
    ang = rng.uniform(0, 2 * np.pi)
    grad = float(rng.uniform(0.0, 0.25))
    g = 1.0 - vig * r2 / 2 + grad * ((xx / w - 0.5) * math.cos(ang) + (yy / h - 0.5) * math.sin(ang))
    img = img * wb[None, None, :] * g[..., None]
    # auto-exposure on the 95th luminance percentile
    luma = img @ np.array([0.299, 0.587, 0.114], np.float32)
    gain = float(np.clip(rng.uniform(*exposure_target) / max(float(np.percentile(luma, 95)), 1.0), 0.6, 3.0))
    img *= gain
    info.update(white_balance=wb.round(3).tolist(), vignetting=round(vig, 3), gradient=round(grad, 3), gain=round(gain, 3))
    # optics blur, sometimes motion blur
    sigma = float(rng.uniform(0.3, 1.1))
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    info["blur_sigma"] = round(sigma, 3)
    if rng.random() < 0.2:
        length = int(rng.integers(3, 8))
        k = np.zeros((length, length), np.float32)
        k[length // 2] = 1.0
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        k = cv2.warpAffine(k, rot, (length, length))
        img = cv2.filter2D(img, -1, k / max(float(k.sum()), 1e-6))
        info["motion_blur_px"] = length
    # Bayer mosaic + demosaic (colour fringes at sharp edges)
    if rng.random() < 0.5:
        raw = np.clip(img, 0, 255).astype(np.uint8)
        bayer = np.zeros((h, w), np.uint8)
        bayer[0::2, 0::2] = raw[0::2, 0::2, 0]
        bayer[0::2, 1::2] = raw[0::2, 1::2, 1]
        bayer[1::2, 0::2] = raw[1::2, 0::2, 1]
        bayer[1::2, 1::2] = raw[1::2, 1::2, 2]
        img = cv2.cvtColor(bayer, cv2.COLOR_BayerRG2RGB).astype(np.float32)
        info["demosaic"] = True
    # shot noise (∝ √signal) + read noise, slightly stronger when the gain is high
    k_shot = float(rng.uniform(0.02, 0.12)) * gain
    read = float(rng.uniform(0.5, 2.5)) * math.sqrt(gain)
    img = img + rng.standard_normal(img.shape).astype(np.float32) * np.sqrt(np.maximum(img, 0) * k_shot + read * read)
    info.update(shot_noise=round(k_shot, 4), read_noise=round(read, 3))
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    # JPEG artefacts (most robot pipelines stream compressed colour)
    if rng.random() < 0.8:
        q = int(rng.integers(55, 96))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            info["jpeg_quality"] = q
    return out, info
