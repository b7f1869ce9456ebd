"""A phone camera's image formation for the query photos: exposure, sensor noise, shake, glare,
JPEG.

The renderer draws display values (0-255 for a white surface in full light). A user's photo is
not that: the phone meters the scene and picks an exposure time and a gain, the sensor counts
photons (Poisson) and adds read noise (Gaussian), a hand-held video frame of 1/30 s smears the
image, bright lamps and lit windows clip and spread veiling glare, and the result is gamma
encoded and written as a JPEG. At night this lifts the scene out of the lowest 8-bit levels and
brings the noise up with it, which is what distinguishes a night photo from a dimmed day one.

The model, per photo (all of it seeded by the photo's name, so a photo is deterministic):

1. Scene luminance: the rendered values are decoded from sRGB to linear and scaled so that a
   white surface in full light has the condition's ``white_luminance`` (cd/m^2).
2. Exposure: the phone meters the frame's mean luminance and chooses time ``t`` (up to
   ``max_exposure``) and then gain ``g`` (up to ``max_gain``) to put it at ``target_grey`` of
   full scale; once ``t`` is at its longest, the frame's median decides the gain (low-light
   metering); what the limits do not reach stays dark.
3. Sensor (Foi et al. 2008, Poissonian-Gaussian): electrons per output pixel from the camera
   equation, Poisson shot noise on them, Gaussian read noise whose level follows the fit
   of Brooks et al. 2019 between shot and read noise of real phone and DSLR sensors; then the
   gain and clipping at full scale. The noise is one for the three channels (demosaicked
   frames), and the colour is denoised away as the gain rises.
4. Shake: a linear motion blur of ``omega * t * f`` pixels in a random direction, ``omega``
   drawn up to the angular rate the reciprocal rule allows.
5. Glare: a share ``veiling_glare`` of the light spread wide, and the light above full scale
   bled into a narrow halo (bloom around lamps and lit windows).
6. sRGB encoding and a JPEG round trip at ``jpeg_quality``.

The parameters and their sources are in docs/sim.md, "A phone camera's night". They were
fixed on 2026-12-18 from the sources there, then calibrated on 2026-12-24 against the real
night's statistics (docs/night.md: tolerances stated before any method was measured on the
calibrated night), never against a method's recall.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

# Photometry of the query conditions: the luminance (cd/m^2) of a white Lambertian surface in
# the condition's full light, i.e. illuminance / pi. Morning: the sun 18 degrees up under half
# cloud, ~20,000 lux; dusk: the sun at the horizon, ~400 lux (the standard sunset figure);
# night: street lighting, scaled so that the lamp-lit road of the city averages 1.0 cd/m^2
# (asphalt under the lamps of seed 0, measured once, 2026-12-18),
# EN 13201-2's class M3 (its classes M1-M6 span 2.0-0.3 cd/m^2).
WHITE_LUMINANCE = {"morning": 20000.0 / math.pi, "dusk": 480.0, "night": 68.0}


@dataclass(frozen=True)
class PhoneCamera:
    """A phone's main camera filming video, seen at the photo's resolution. Calibrated on
    2026-12-24 to the real night of Gardens Point Walking (a 2014 phone's video; docs/night.md,
    "The synthetic night against the real one"): a module of that generation (1.12 um pixels,
    f/2.2, 13 MP: Samsung Galaxy S4 / Sony IMX135 class), video's 1/30 s, the low-light
    metering and the colour and noise of demosaicked, chroma-denoised frames. Until then it
    was a Pixel 3-class photo camera (1.4 um, f/1.8, 1/15 s), whose night was darker, kept its
    colour and carried less noise than its day: the real night is the opposite."""

    sensor_width: int = 4128  # pixels of the full-resolution sensor (4128 x 3096)
    pixel_um: float = 1.12
    f_number: float = 2.2
    quantum_efficiency: float = 0.5  # green channel, with the colour filter's ~1/3 share below
    filter_share: float = 0.33
    lens_transmission: float = 0.9
    full_well: float = 3200.0  # electrons of one 1.12 um sensor pixel at base gain (5,000 at 1.4)
    max_exposure: float = 1 / 30  # s: one video frame at 30 frames a second
    min_exposure: float = 1 / 8000
    max_gain: float = 64.0  # ISO 3200 over base ISO 50
    target_grey: float = 0.18  # of full scale, for the metered mean (middle grey)
    # in low light (the longest exposure reached) the phone meters this percentile of the
    # frame, not its mean: lamps and lit windows no longer hold the street down in the dark
    # (the real night's median is 128 of 255, brighter than its day's 59)
    low_light_percentile: float = 50.0
    # the colour left after the ISP's chroma denoising: min(1, chroma_gain / gain), all of it
    # up to ISO 300, half at ISO 600 (dusk's median), 9% at ISO 3200 (the night's): the real
    # night is grey, the day keeps its colour
    chroma_gain: float = 6.0
    shake_rate: float = 1.7  # deg/s: the most the reciprocal rule (blur 1/1443 of the diagonal
    #                          at t = 1/f) allows; each photo draws its rate uniformly below it
    veiling_glare: float = 0.02  # share of all light spread wide (phone lenses: 1-3%)
    glare_sigma: float = 0.08  # of the image's width: the wide part of the glare
    bloom_sigma: float = 3.0  # pixels: the halo of clipped light
    jpeg_quality: int = 90

    def to_json(self) -> dict:
        return asdict(self)

    def electrons_per_nit_second(self, width: int) -> float:
        """Electrons per output pixel per (cd/m^2 * s): the camera equation
        E = L * pi * T / (4 N^2) lux on the sensor, 4,090 photons per um^2 per lux-second
        at 555 nm, times the pixel's area, quantum efficiency and colour filter share, and
        the sensor pixels that one output pixel of a ``width``-wide photo averages."""
        lux_per_nit = math.pi * self.lens_transmission / (4 * self.f_number**2)
        per_pixel = 4090.0 * self.pixel_um**2 * self.quantum_efficiency * self.filter_share
        binning = (self.sensor_width / width) ** 2
        return lux_per_nit * per_pixel * binning

    def noise_parameters(self, gain: float, width: int) -> tuple[float, float]:
        """Foi et al.'s (a, b) of the normalised signal y in [0, 1] at ``gain``: the variance
        is a * y + b. ``a`` is the gain over the full well of an output pixel; ``b`` follows
        Brooks et al. 2019's fit of real sensors at full resolution,
        log(read variance) = 2.18 log(shot) + 1.20, scaled down by the binning."""
        binning = (self.sensor_width / width) ** 2
        shot_full = gain / self.full_well  # one sensor pixel, normalised to its full well
        read_full = math.exp(2.18 * math.log(shot_full) + 1.20)
        return shot_full / binning, read_full / binning


@dataclass(frozen=True)
class Exposure:
    """What the camera chose for one photo, and what it did."""

    time: float
    gain: float
    shake_px: float
    shake_angle: float
    mean_luminance: float  # metered (the mean, or the low-light percentile), cd/m^2


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    v = np.clip(v, 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.power(v, 1 / 2.4) - 0.055)


def meter(radiance: np.ndarray, camera: PhoneCamera, rng: np.random.Generator
          ) -> Exposure:
    """Exposure time and gain for a linear ``radiance`` image (cd/m^2), and the shake.
    The frame's mean is metered; once that needs the longest exposure, the
    ``low_light_percentile`` of the frame decides the gain instead."""
    h, w = radiance.shape[:2]
    mean = float(radiance.mean())
    # normalised signal of the metered mean = mean * k * t * g / full well of an output pixel
    k = camera.electrons_per_nit_second(w)
    full = camera.full_well * (camera.sensor_width / w) ** 2
    tg = camera.target_grey * full / max(mean * k, 1e-12)
    t = float(np.clip(tg, camera.min_exposure, camera.max_exposure))
    metered = mean
    if t >= camera.max_exposure and camera.low_light_percentile is not None:
        metered = float(np.percentile(radiance, camera.low_light_percentile))
        tg = camera.target_grey * full / max(metered * k, 1e-12)
    g = float(np.clip(tg / t, 1.0, camera.max_gain))
    focal_px = (w / 2) / math.tan(math.radians(34.0))  # ~68 deg horizontal at the sensor
    rate = float(rng.uniform(0.0, camera.shake_rate))
    shake = math.radians(rate) * t * focal_px
    return Exposure(t, g, shake, float(rng.uniform(0, math.pi)), metered)


def _motion_kernel(length: float, angle: float) -> np.ndarray | None:
    if length < 0.5:
        return None
    size = int(math.ceil(length)) | 1
    size = max(size, 3)
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = math.cos(angle) * length / 2, math.sin(angle) * length / 2
    n = max(8, int(length * 4))
    for s in np.linspace(-1.0, 1.0, n):  # a line of sub-pixel samples, bilinearly splatted
        x, y = c + s * dx, c + s * dy
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        for xx, yy, wgt in ((x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                            (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)):
            if 0 <= xx < size and 0 <= yy < size:
                kernel[yy, xx] += wgt
    return kernel / kernel.sum()


def _wide_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of ``sigma`` pixels, done at an eighth of the size (it is smooth)."""
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(1, w // 8), max(1, h // 8)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / 8, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def add_sensor_noise(signal: np.ndarray, camera: PhoneCamera, gain: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Poisson-Gaussian noise on a normalised signal (1 = full scale at ``gain``): electrons
    are counted, read noise added, and the gain applied (unclipped)."""
    a, b = camera.noise_parameters(gain, signal.shape[1])
    electrons = rng.poisson(np.maximum(signal, 0.0) / a).astype(np.float32)
    return electrons * np.float32(a) + rng.normal(0.0, math.sqrt(b),
                                                   signal.shape).astype(np.float32)


def expose(rendered: np.ndarray, condition: str, seed: list[int],
           camera: PhoneCamera | None = None) -> tuple[np.ndarray, Exposure]:
    """The phone photo (BGR uint8) of a rendered image (float or uint8 display values, BGR,
    not clipped: lamps and lit windows may exceed 255) taken at ``condition``."""
    camera = camera or PhoneCamera()
    rng = np.random.default_rng(seed)
    rendered = np.asarray(rendered, np.float32)
    # above 255 the renderer's values are light beyond white: linear, not gamma encoded
    display = np.minimum(rendered, 255.0) / 255.0
    linear = srgb_to_linear(display) + np.maximum(rendered - 255.0, 0.0) / 255.0
    radiance = linear * np.float32(WHITE_LUMINANCE[condition])
    exposure = meter(radiance.mean(axis=2), camera, rng)
    w = radiance.shape[1]
    k = camera.electrons_per_nit_second(w)
    full = camera.full_well * (camera.sensor_width / w) ** 2
    # normalised signal at base gain (1 = full well), before the gain
    signal = radiance * np.float32(k * exposure.time / full)
    kernel = _motion_kernel(exposure.shake_px, exposure.shake_angle)
    if kernel is not None:
        signal = cv2.filter2D(signal, -1, kernel, borderType=cv2.BORDER_REFLECT)
    # veiling glare: a share of all light spread wide, and clipped light bled into a halo
    wide = _wide_blur(signal, camera.glare_sigma * w)
    over = np.maximum(signal * np.float32(exposure.gain) - 1.0, 0.0) / np.float32(exposure.gain)
    halo = cv2.GaussianBlur(over, (0, 0), camera.bloom_sigma, borderType=cv2.BORDER_REFLECT)
    signal = (1 - camera.veiling_glare) * signal + camera.veiling_glare * wide + halo
    signal = signal * np.float32(exposure.gain)
    # one noise for the three channels: demosaicking interpolates each output pixel's colours
    # from the same photosites, and chroma denoising removes what differs between them
    luma = signal.mean(axis=2, keepdims=True)
    noisy = signal + (add_sensor_noise(luma, camera, exposure.gain, rng) - luma)
    keep = min(1.0, camera.chroma_gain / exposure.gain)
    if keep < 1.0:
        grey = noisy.mean(axis=2, keepdims=True)
        noisy = grey + (noisy - grey) * np.float32(keep)
    encoded = linear_to_srgb(noisy) * 255.0
    photo = np.clip(np.rint(encoded), 0, 255).astype(np.uint8)
    ok, jpeg = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, camera.jpeg_quality])
    return cv2.imdecode(jpeg, cv2.IMREAD_COLOR), exposure
