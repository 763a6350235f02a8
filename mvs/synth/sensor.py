"""A camera sensor for synthetic radiance: exposure, optics, noise, tone curve and JPEG.

Order, as in a camera: exposure gain and white balance (per view, so brightness changes between
views), vignetting and a slight Gaussian blur (optics), shot and read noise (Poisson-Gaussian, in
linear intensity), sRGB encoding, 8-bit quantisation, and for some views JPEG compression.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

from mvs.check import check_shape, require
from mvs.errors import ConfigError
from mvs.synth.textures import linear_to_srgb


@dataclass(frozen=True)
class SensorView:
    """Sensor settings of one view.

    Attributes:
        gain: exposure multiplier on linear radiance.
        white_balance: (3,) per-channel multipliers.
        vignetting: relative fall-off at the image corner (0 = none).
        blur_sigma: Gaussian blur in pixels (0 = none).
        shot_noise: variance per unit intensity (Poisson part).
        read_noise: standard deviation of the signal-independent part.
        jpeg_quality: Pillow JPEG quality, or None for a lossless (PNG) image.
    """

    gain: float
    white_balance: np.ndarray
    vignetting: float
    blur_sigma: float
    shot_noise: float
    read_noise: float
    jpeg_quality: int | None

    def __post_init__(self) -> None:
        require(self.gain > 0, ConfigError, f"SensorView.gain must be > 0, got {self.gain}")
        require(self.blur_sigma >= 0, ConfigError, f"SensorView.blur_sigma must be >= 0, got {self.blur_sigma}")
        q = self.jpeg_quality
        require(q is None or 1 <= q <= 95, ConfigError, f"SensorView.jpeg_quality must be in 1..95, got {q}")


def auto_exposure(radiance: np.ndarray, key: float) -> float:
    """Gain that maps the mean luminance of (V, H, W, 3) linear radiance to ``key``."""
    check_shape(radiance, "V H W 3", "radiance")
    lum = radiance @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    return float(key / max(float(lum.mean()), 1e-6))


def random_sensors(rng: np.random.Generator, views: int, exposure: float) -> list[SensorView]:
    """Per-view settings of one camera session: shared noise level and blur range, per-view exposure
    and white-balance drift, JPEG on some views (or none)."""
    shot = float(np.exp(rng.uniform(np.log(1e-4), np.log(3e-3))))
    read = float(np.exp(rng.uniform(np.log(5e-4), np.log(5e-3))))
    vignetting = rng.uniform(0.0, 0.35)
    blur_lo = rng.uniform(0.25, 0.6)
    jpeg_share = 0.0 if rng.uniform() < 0.4 else rng.uniform(0.2, 1.0)
    drift = rng.uniform(0.03, 0.25)  # how much exposure wanders between views (log scale)
    sensors = []
    for _ in range(views):
        wb = np.exp(rng.normal(0.0, 0.03, size=3))
        sensors.append(
            SensorView(
                gain=float(exposure * np.exp(rng.normal(0.0, drift))),
                white_balance=wb / wb.mean(),
                vignetting=vignetting,
                blur_sigma=float(rng.uniform(blur_lo, blur_lo + 0.4)),
                shot_noise=shot,
                read_noise=read,
                jpeg_quality=int(rng.integers(55, 96)) if rng.uniform() < jpeg_share else None,
            )
        )
    return sensors


def _gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (H, W, C) with edge replication."""
    if sigma <= 0:
        return image
    radius = max(1, int(np.ceil(3.0 * sigma)))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps = (taps / taps.sum()).astype(np.float32)
    out = image
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (radius, radius)
        padded = np.pad(out, pad, mode="edge")
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for k, w in enumerate(taps):
            acc += w * (padded[k : k + n] if axis == 0 else padded[:, k : k + n])
        out = acc
    return out


def expose(radiance: np.ndarray, sensor: SensorView, rng: np.random.Generator) -> tuple[np.ndarray, bytes | None]:
    """Turn one view's linear radiance into the image a camera would store.

    Args:
        radiance: (H, W, 3) float32 linear radiance.
        sensor: this view's settings.
        rng: noise source.

    Returns:
        image: (H, W, 3) uint8 sRGB, exactly what a reader of the stored file gets back.
        jpeg: the encoded JPEG file for views with a JPEG quality, else None.
    """
    sizes = check_shape(radiance, "H W 3", "radiance")
    H, W = sizes["H"], sizes["W"]
    x = radiance * np.float32(sensor.gain) * sensor.white_balance.astype(np.float32)
    if sensor.vignetting > 0:
        yy, xx = np.meshgrid(np.linspace(-1, 1, H), np.linspace(-1, 1, W), indexing="ij")
        x = x * (1.0 - sensor.vignetting * 0.5 * (xx**2 + yy**2)).astype(np.float32)[..., None]
    x = _gaussian_blur(x, sensor.blur_sigma)
    sigma = np.sqrt(sensor.shot_noise * np.clip(x, 0.0, None) + sensor.read_noise**2)
    x = x + sigma * rng.standard_normal(x.shape, dtype=np.float32)
    image = np.round(linear_to_srgb(x) * 255.0).astype(np.uint8)
    if sensor.jpeg_quality is None:
        return image, None
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=sensor.jpeg_quality)
    encoded = buffer.getvalue()
    decoded = np.asarray(Image.open(io.BytesIO(encoded)).convert("RGB"))
    return decoded, encoded
