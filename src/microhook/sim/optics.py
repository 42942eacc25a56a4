"""Microscope optics: depth-dependent defocus blur, illumination and the sensor.

PSF (documented choice): a Gaussian whose standard deviation is
``sigma = sqrt((NA |dz| / 2)^2 + (0.21 lambda / NA)^2)``. The first term matches the
second moment of the geometric blur circle (a pillbox of diameter ``2 NA |dz|`` has
sigma = diameter / 4); the second is the Gaussian approximation of the diffraction spot.
Pixel integration comes from anti-aliased rasterisation (a 1-pixel box).

Every object is rasterised as an absorbance map with a per-pixel depth. ``DefocusBlur``
splits such a map into depth layers at geometrically spaced blur levels (each pixel's
absorbance shared linearly between its two neighbouring levels), blurs each layer with
its own PSF and sums them: blur follows each surface point's own depth. Large blurs are
computed on an area-downsampled copy (exactly accounted for in the PSF width).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from microhook.sim.config import IlluminationConfig, OpticsConfig, SensorConfig


def diffraction_sigma_um(optics: OpticsConfig) -> float:
    """Gaussian sigma of the in-focus diffraction spot, ``0.21 lambda / NA``."""
    return 0.21 * optics.wavelength_um / optics.numerical_aperture


def psf_sigma_um(dz: np.ndarray | float, optics: OpticsConfig) -> np.ndarray:
    """Gaussian PSF sigma (um) at defocus ``dz``."""
    geometric = 0.5 * optics.numerical_aperture * np.abs(dz)
    return np.sqrt(geometric**2 + diffraction_sigma_um(optics) ** 2)


def depth_of_field_um(optics: OpticsConfig) -> float:
    """Nominal depth of field ``lambda/NA^2 + e/(M NA)``."""
    na = optics.numerical_aperture
    return optics.wavelength_um / na**2 + optics.sensor_pixel_um / (optics.magnification * na)


def sharpness_limit_um(optics: OpticsConfig) -> float:
    """Largest geometric blur-circle diameter still "sharp": ``lambda/NA + e/M``.

    It is the criterion behind the DoF formula: a blur circle no larger than the
    diffraction spot plus one object-side pixel. ``2 NA |dz| <= limit`` holds over a
    depth range equal to ``depth_of_field_um``.
    """
    return optics.wavelength_um / optics.numerical_aperture + (
        optics.sensor_pixel_um / optics.magnification
    )


@dataclass
class DefocusBlur:
    """Blurs absorbance maps whose depth varies per pixel (see the module docstring)."""

    optics: OpticsConfig
    level_ratio: float = 1.15
    """Ratio between neighbouring blur levels."""
    max_direct_sigma_px: float = 3.0
    """Above this, blur on a downsampled copy."""

    def __post_init__(self) -> None:
        self.sigma0_px = diffraction_sigma_um(self.optics) / self.optics.um_per_px
        self._log_ratio = float(np.log(self.level_ratio))

    def sigma_px(self, dz: np.ndarray) -> np.ndarray:
        return psf_sigma_um(dz, self.optics) / self.optics.um_per_px

    def level_sigma(self, k: int) -> float:
        return self.sigma0_px * self.level_ratio**k

    def blur_into(
        self,
        out: np.ndarray,
        absorbance: np.ndarray,
        dz: np.ndarray | float,
        top: int,
        left: int,
    ) -> None:
        """Add the defocused ``absorbance`` crop (placed at ``top, left`` in ``out``).

        ``dz`` is the defocus of each crop pixel (or one number for the whole crop).
        Parts that fall outside ``out`` are dropped; the crop's own border is extended
        by replication (objects that continue past the canvas keep continuing).
        """
        sigma = self.sigma_px(np.asarray(dz, dtype=np.float32))
        position = np.log(np.maximum(sigma, self.sigma0_px) / self.sigma0_px) / self._log_ratio
        if position.ndim == 0:
            position = np.full(absorbance.shape, float(position), dtype=np.float32)
        level = np.floor(position).astype(np.int32)
        frac = (position - level).astype(np.float32)
        present = (absorbance.max(axis=-1) if absorbance.ndim == 3 else absorbance) > 0
        if not present.any():
            return
        channels = (...,) if absorbance.ndim == 2 else (..., None)
        low = absorbance * (1.0 - frac)[channels]
        high = absorbance * frac[channels]
        used = np.unique(level[present])
        for k in np.union1d(used, used + 1):
            # Level k collects the lower share of pixels at k and the upper of those at k-1.
            at_k, below_k = (level == k) & present, (level == k - 1) & present
            if not (at_k.any() or below_k.any()):
                continue
            layer = np.where(at_k[channels], low, 0.0) + np.where(below_k[channels], high, 0.0)
            self._blur_layer_into(
                out, layer.astype(np.float32), at_k | below_k, self.level_sigma(int(k)), top, left
            )

    def _blur_layer_into(
        self,
        out: np.ndarray,
        layer: np.ndarray,
        support: np.ndarray,
        sigma: float,
        top: int,
        left: int,
    ) -> None:
        rows = np.flatnonzero(support.any(axis=1))
        cols = np.flatnonzero(support.any(axis=0))
        factor = max(1, int(sigma / self.max_direct_sigma_px))
        pad = int(np.ceil(3.5 * sigma)) + 2 * factor
        r0, r1 = rows[0] - pad, rows[-1] + 1 + pad
        c0, c1 = cols[0] - pad, cols[-1] + 1 + pad
        # Round the padded window up to whole downsampling blocks.
        r1 += (-(r1 - r0)) % factor
        c1 += (-(c1 - c0)) % factor
        h, w = layer.shape[:2]
        crop = layer[max(r0, 0) : min(r1, h), max(c0, 0) : min(c1, w)]
        crop = cv2.copyMakeBorder(
            crop,
            max(0, -r0),
            max(0, r1 - h),
            max(0, -c0),
            max(0, c1 - w),
            cv2.BORDER_REPLICATE,
        )
        if factor > 1:
            small = cv2.resize(
                crop,
                (crop.shape[1] // factor, crop.shape[0] // factor),
                interpolation=cv2.INTER_AREA,
            )
            # Area averaging (a box of `factor` px) and linear upsampling (a triangle of
            # `factor` px) add (f^2-1)/12 + f^2/6 px^2 of variance; take it off the Gaussian.
            remaining = sigma**2 - (factor**2 - 1) / 12.0 - factor**2 / 6.0
            small_sigma = np.sqrt(max(remaining, 0.25)) / factor
            small = cv2.GaussianBlur(small, (0, 0), small_sigma, borderType=cv2.BORDER_REPLICATE)
            blurred = cv2.resize(
                small, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_LINEAR
            )
        else:
            blurred = cv2.GaussianBlur(crop, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        # Place the window into `out` (in out's coordinates), clipping at out's border.
        y0, x0 = top + r0, left + c0
        oy0, ox0 = max(y0, 0), max(x0, 0)
        oy1 = min(y0 + blurred.shape[0], out.shape[0])
        ox1 = min(x0 + blurred.shape[1], out.shape[1])
        if oy1 <= oy0 or ox1 <= ox0:
            return
        out[oy0:oy1, ox0:ox1] += blurred[oy0 - y0 : oy1 - y0, ox0 - x0 : ox1 - x0]


def illumination_field(
    config: IlluminationConfig, optics: OpticsConfig, rng: np.random.Generator
) -> np.ndarray:
    """Static (H, W, 3) lamp intensity: vignetting times a slow random field."""
    n = optics.roi_px
    coords = (np.arange(n, dtype=np.float32) + 0.5 - n / 2) / (n / 2)
    xx, yy = np.meshgrid(coords, coords)
    radial = 1.0 - config.vignetting * (xx**2 + yy**2) / 2.0
    noise = rng.standard_normal((n, n)).astype(np.float32)
    sigma_px = config.field_scale_um / optics.um_per_px
    slow = cv2.GaussianBlur(noise, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    # Zero mean, unit spread: the field varies the lamp about `brightness`, never scales it.
    slow = (slow - slow.mean()) / max(float(slow.std()), 1e-6)
    gain = radial * (1.0 + config.field_amplitude * slow)
    color = np.asarray(config.color, dtype=np.float32)
    return (config.brightness * gain)[..., None] * color[None, None, :]


def expose(
    intensity: np.ndarray, sensor: SensorConfig, rng: np.random.Generator | None
) -> np.ndarray:
    """Sensor: shot and read noise in electrons, then 8-bit quantisation."""
    electrons = intensity * sensor.full_well_e
    if sensor.noise and rng is not None:
        noise_std = np.sqrt(np.maximum(electrons, 0.0) + sensor.read_noise_e**2)
        electrons = electrons + noise_std * rng.standard_normal(intensity.shape, dtype=np.float32)
    dn = electrons * (255.0 / sensor.full_well_e)
    return np.clip(dn + 0.5, 0, 255).astype(np.uint8)
