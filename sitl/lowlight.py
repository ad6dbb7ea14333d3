"""A physically based low-light image sensor (grey, linear response).

The chain for one pixel, all in the pixel's own units:

    scene illuminance E [lux] on a Lambertian surface of reflectance rho
      -> luminance  L = rho * E / pi                     [cd/m^2]
      -> image-plane illuminance  E_img = L * pi * T / (4 N^2) = rho * E * T / (4 N^2)   [lux]
      -> photons per pixel  = E_img * PHOTONS_PER_LUX_S_M2 * pixel_area * exposure_s
      -> mean photo-electrons  mu_e = QE * photons
      -> electrons  n = Poisson(mu_e + dark_e_per_s * exposure_s) + Normal(0, read_noise_e)
      -> DN  = clip(round(black_level_dn + gain * base_gain_dn_per_e * n), 0, 255)

so the mean and variance of the 8-bit output (away from clipping) are

    mean_dn = black_level_dn + G * (mu_e + mu_dark)
    var_dn  = G^2 * (mu_e + mu_dark + read_noise_e^2) + 1/12        (G = gain * base_gain_dn_per_e)

(``expected_stats`` returns exactly these.) The constants default to the ZED 2's native pixel (2 um,
OV4689-class, Bayer colour filter, so QE x filter ~0.35) behind its f/1.8 lens: at 1 lux, reflectance
0.5 and 1/30 s about 6.6 photo-electrons reach one native pixel. Output modes smaller than the native
2208 px width combine k x k native pixels (``SensorParams.binned``; sitl.camera does this: k = 1.73 at
HD720, 3.45 at 640x360), so a 640x360 pixel collects about 79 electrons at 1 lux and 8 at 0.1 lux
(moonlit): shot noise dominates, as in the real camera.

Auto exposure mimics the camera's: both sensors of a stereo pair share one exposure and one gain, chosen
from the expected mean signal (not from the noisy image, so it is deterministic): longest exposure up to
the frame time first, then analogue gain up to ``max_gain``, to bring the mean to ``target_dn``.
Optional motion blur integrates the scene along a straight path during the exposure, before the noise.

Photometric assumption for REAL images (``degrade_image``): the 8-bit value / 255 is taken as the
relative linear radiance of a well-lit scene, i.e. used as the reflectance rho above. The same model then
decides how many electrons each pixel collects at ``lux``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.errors import DataError

# Photon flux of 1 lux at 555 nm (683 lm/W): 1 / 683 W/m^2 / (h c / 555 nm) = 4.09e15 photons / (s m^2).
# Broadband white light has somewhat more photons per lux; 555 nm keeps it conservative and simple.
PHOTONS_PER_LUX_S_M2 = 4.09e15


@dataclass(frozen=True)
class SensorParams:
    """Constants of the simulated sensor. Defaults: a ZED 2-like OV4689-class 2 um pixel."""

    pixel_pitch_m: float = 2.0e-6       # pixel side
    f_number: float = 1.8               # lens aperture N
    lens_transmission: float = 0.9      # T
    quantum_efficiency: float = 0.35    # QE x colour-filter transmission, averaged over the visible band
    full_well_e: float = 10000.0        # electrons at saturation
    read_noise_e: float = 2.0           # rms, referred to the input, at high gain
    dark_e_per_s: float = 5.0           # dark current at room temperature
    black_level_dn: float = 2.0         # output offset so that noise below zero is not all clipped
    base_gain_dn_per_e: float = 255.0 / 10000.0   # gain 1: full well maps to 255
    max_gain: float = 64.0              # highest analogue gain the camera's auto exposure uses
    max_exposure_s: float = 1.0 / 30.0  # the frame time at 30 fps
    min_exposure_s: float = 1.0e-4
    target_dn: float = 110.0            # auto exposure aims the mean signal here

    def binned(self, k: float) -> "SensorParams":
        """The same sensor read out with k x k native pixels combined per output pixel (k >= 1).

        Light per output pixel grows k^2 (pixel area), full well k^2, dark current k^2; read noise
        adds in quadrature over k^2 reads (x k). The gain table keeps full well -> 255 at gain 1.
        """
        if not k >= 1.0:
            raise DataError(f"binning factor {k!r}: must be >= 1")
        return SensorParams(self.pixel_pitch_m * k, self.f_number, self.lens_transmission,
                            self.quantum_efficiency, self.full_well_e * k * k, self.read_noise_e * k,
                            self.dark_e_per_s * k * k, self.black_level_dn, self.base_gain_dn_per_e / (k * k),
                            self.max_gain, self.max_exposure_s, self.min_exposure_s, self.target_dn)

    def electrons_per_lux_s(self) -> float:
        """Mean photo-electrons per (lux * second) for reflectance 1."""
        image_plane = self.lens_transmission / (4.0 * self.f_number ** 2)
        return image_plane * PHOTONS_PER_LUX_S_M2 * self.pixel_pitch_m ** 2 * self.quantum_efficiency


@dataclass(frozen=True)
class Exposure:
    """One exposure setting: time and analogue gain (gain 1 = ``base_gain_dn_per_e``)."""

    exposure_s: float
    gain: float


def _check_lux(lux: float) -> float:
    if not (isinstance(lux, (int, float)) and math.isfinite(lux) and lux >= 0.0):
        raise DataError(f"illumination lux = {lux!r}: must be a finite number >= 0")
    return float(lux)


def _as_reflectance(image: np.ndarray) -> np.ndarray:
    """uint8 grey -> value / 255; float -> taken as reflectance in [0, 1] (clipped)."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise DataError(f"image must be a 2-D grey array, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.clip(arr.astype(np.float32), 0.0, 1.0)


def motion_blur(image: np.ndarray, blur_px: tuple[float, float]) -> np.ndarray:
    """Average ``image`` (float HxW) along a straight path of (dx, dy) pixels centred on each pixel."""
    dx, dy = float(blur_px[0]), float(blur_px[1])
    if math.hypot(dx, dy) < 0.5:
        return image
    n = 2 * int(math.ceil(max(abs(dx), abs(dy)) / 2.0)) + 1     # odd, covers the path
    kernel = np.zeros((n, n), np.float32)
    c = n // 2
    for s in np.linspace(-0.5, 0.5, 4 * n):                     # dense samples along the path
        kernel[int(round(c + s * dy)), int(round(c + s * dx))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)


class LowLightCamera:
    """The sensor model. ``expose`` turns a reflectance image and an illumination into an 8-bit frame."""

    def __init__(self, params: SensorParams | None = None) -> None:
        self.params = params or SensorParams()

    def mean_electrons(self, reflectance: np.ndarray | float, lux: float, exposure_s: float) -> np.ndarray:
        """Mean photo-electrons (without dark current) per pixel; same shape as ``reflectance``."""
        return np.asarray(reflectance, np.float32) * np.float32(
            self.params.electrons_per_lux_s() * _check_lux(lux) * exposure_s)

    def auto_exposure(self, mean_reflectance: float, lux: float) -> Exposure:
        """Exposure and gain that bring the expected mean signal to ``target_dn`` (deterministic)."""
        p = self.params
        lux = _check_lux(lux)
        want_e = (p.target_dn - p.black_level_dn) / p.base_gain_dn_per_e   # electrons at gain 1
        rate = max(mean_reflectance, 1e-3) * p.electrons_per_lux_s() * lux + p.dark_e_per_s
        exposure_s = min(p.max_exposure_s, max(p.min_exposure_s, want_e / rate))
        gain = min(p.max_gain, max(1.0, want_e / (rate * exposure_s)))
        return Exposure(exposure_s, gain)

    def expected_stats(self, reflectance: float, lux: float, exposure: Exposure) -> tuple[float, float]:
        """(mean_dn, var_dn) of the output for a uniform patch, ignoring clipping at 0 and 255."""
        p = self.params
        mu = float(self.mean_electrons(reflectance, lux, exposure.exposure_s)) + p.dark_e_per_s * exposure.exposure_s
        g = exposure.gain * p.base_gain_dn_per_e
        return p.black_level_dn + g * mu, g * g * (mu + p.read_noise_e ** 2) + 1.0 / 12.0

    def expose(self, radiance: np.ndarray, lux: float, rng: np.random.Generator,
               exposure_s: float | None = None, gain: float | None = None,
               blur_px: tuple[float, float] | None = None) -> np.ndarray:
        """One 8-bit grey frame (uint8 HxW).

        ``radiance``: HxW reflectance in [0, 1] (float) or a uint8 grey image (value / 255).
        ``lux``: scene illumination. ``exposure_s`` / ``gain``: fixed settings; None = auto exposure
        from this image's mean. ``blur_px``: (dx, dy) image motion during the exposure, pixels.
        """
        rho = _as_reflectance(radiance)
        if exposure_s is None or gain is None:
            auto = self.auto_exposure(float(rho.mean()), lux)
            exposure_s = auto.exposure_s if exposure_s is None else exposure_s
            gain = auto.gain if gain is None else gain
        return self._sense(rho, lux, rng, Exposure(float(exposure_s), float(gain)), blur_px)

    def expose_pair(self, left: np.ndarray, right: np.ndarray, lux: float, rng: np.random.Generator,
                    blur_px: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, Exposure]:
        """A stereo pair with one shared auto exposure (from the left image), independent noise."""
        rho_l, rho_r = _as_reflectance(left), _as_reflectance(right)
        setting = self.auto_exposure(float(rho_l.mean()), lux)
        return (self._sense(rho_l, lux, rng, setting, blur_px),
                self._sense(rho_r, lux, rng, setting, blur_px), setting)

    def _sense(self, rho: np.ndarray, lux: float, rng: np.random.Generator, exposure: Exposure,
               blur_px: tuple[float, float] | None) -> np.ndarray:
        p = self.params
        if blur_px is not None:
            rho = motion_blur(rho, blur_px)
        mu = self.mean_electrons(rho, lux, exposure.exposure_s) + np.float32(p.dark_e_per_s * exposure.exposure_s)
        electrons = rng.poisson(np.minimum(mu, 4.0 * p.full_well_e)).astype(np.float32)
        electrons += rng.standard_normal(mu.shape, dtype=np.float32) * np.float32(p.read_noise_e)
        np.minimum(electrons, p.full_well_e, out=electrons)
        dn = p.black_level_dn + (exposure.gain * p.base_gain_dn_per_e) * electrons
        return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def degrade_image(image_u8: np.ndarray, lux: float, rng: np.random.Generator,
                  params: SensorParams | None = None, exposure: Exposure | None = None) -> np.ndarray:
    """Make a REAL well-lit 8-bit image look as the simulated sensor would see it at ``lux``.

    ``image_u8``: uint8 HxW grey or HxWx3 (BGR, converted to grey). Returns uint8 HxW.
    ``exposure``: fixed settings (pass the same one for both images of a stereo pair, as the real
    camera does: see :func:`degrade_pair`); None = auto exposure from this image.
    Deterministic for a given ``rng`` state.
    """
    img = np.asarray(image_u8)
    if img.dtype != np.uint8:
        raise DataError(f"degrade_image needs a uint8 image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    cam = LowLightCamera(params)
    if exposure is None:
        return cam.expose(img, lux, rng)
    return cam.expose(img, lux, rng, exposure_s=exposure.exposure_s, gain=exposure.gain)


def degrade_pair(left_u8: np.ndarray, right_u8: np.ndarray, lux: float, rng: np.random.Generator,
                 params: SensorParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Degrade a real stereo pair with one shared exposure (chosen from the left image)."""
    grey = [cv2.cvtColor(i, cv2.COLOR_BGR2GRAY) if i.ndim == 3 else i for i in (left_u8, right_u8)]
    cam = LowLightCamera(params)
    setting = cam.auto_exposure(float(_as_reflectance(grey[0]).mean()), lux)
    return (degrade_image(grey[0], lux, rng, params, setting), degrade_image(grey[1], lux, rng, params, setting))


__all__ = ["PHOTONS_PER_LUX_S_M2", "SensorParams", "Exposure", "LowLightCamera", "degrade_image",
           "degrade_pair", "motion_blur"]
