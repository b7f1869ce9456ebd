"""The phone camera of the query photos: its noise, exposure, glare and bloom behave as
modelled."""

from __future__ import annotations

import cv2
import numpy as np

from perloc.photo.camera import (
    WHITE_LUMINANCE,
    PhoneCamera,
    add_sensor_noise,
    expose,
    meter,
)


def test_noise_variance_grows_with_the_signal_at_the_models_slope():
    camera = PhoneCamera()
    rng = np.random.default_rng(1)
    for gain in (1.0, 16.0, 64.0):
        a, b = camera.noise_parameters(gain, 640)
        levels = np.linspace(0.02, 0.9, 8)
        variances = []
        for y in levels:
            flat = np.full((400, 640), y, np.float32)
            variances.append(float(add_sensor_noise(flat, camera, gain, rng).var()))
        slope, intercept = np.polyfit(levels, variances, 1)
        assert abs(slope - a) < 0.05 * a, (gain, slope, a)
        # the intercept is the read noise (tiny next to the shot noise): within its own
        # size plus what the slope's estimate leaves
        assert abs(intercept - b) < max(b, 0.02 * a), (gain, intercept, b)
    # a higher gain is noisier at the same output level
    assert camera.noise_parameters(64.0, 640)[0] > 10 * camera.noise_parameters(1.0, 640)[0]


def test_the_phone_exposes_dark_scenes_longer_and_louder_up_to_its_limits():
    camera = PhoneCamera()
    rng = np.random.default_rng(0)
    day = meter(np.full((48, 64), 1000.0), camera, rng)
    dusk = meter(np.full((48, 64), 20.0), camera, rng)
    night = meter(np.full((48, 64), 0.5), camera, rng)
    assert day.gain == 1.0 and day.time < 1 / 100
    assert dusk.time >= day.time and night.time == camera.max_exposure
    assert night.gain > dusk.gain >= 1.0
    dark = meter(np.full((48, 64), 1e-4), camera, rng)  # beyond the limits: stays dark
    assert dark.gain == camera.max_gain and dark.time == camera.max_exposure


def _scene(level: float) -> np.ndarray:
    """A textured grey scene (display values), the same at every level."""
    rng = np.random.default_rng(3)
    base = rng.uniform(40, 200, (240, 320, 1)).astype(np.float32)
    return np.repeat(base, 3, axis=2) * np.float32(level)


def test_a_photo_is_deterministic_in_its_seed_and_noisier_at_night():
    light = _scene(1.0)
    dark = _scene(0.4)  # a lamp-lit street: ~0.5 cd/m^2, within the camera's reach at 1/30 s
    a, e_night = expose(dark, "night", [0, 1])
    b, _ = expose(dark, "night", [0, 1])
    c, _ = expose(dark, "night", [0, 2])
    assert e_night.gain > 8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # by day and by night the camera brings the scene to a similar brightness, and the
    # night photo carries more noise (two seeds differ more)
    day1, e_day = expose(light, "morning", [0, 1])
    day2, _ = expose(light, "morning", [0, 2])
    assert e_day.gain == 1.0
    noise_night = np.abs(a.astype(float) - c.astype(float)).mean()
    noise_day = np.abs(day1.astype(float) - day2.astype(float)).mean()
    assert noise_night > 2 * noise_day
    assert abs(a.mean() - day1.mean()) < 40
    assert WHITE_LUMINANCE["night"] < WHITE_LUMINANCE["dusk"] < WHITE_LUMINANCE["morning"]


def test_light_beyond_full_scale_blooms_into_its_surroundings():
    light = np.full((240, 320, 3), 20.0, np.float32)
    lamp = light.copy()
    lamp[118:122, 158:162] = 255.0 * 400  # a lamp head, far brighter than white
    plain, _ = expose(light, "night", [5])
    lit, _ = expose(lamp, "night", [5])
    ring = np.ones((240, 320), bool)
    ring[116:124, 156:164] = False  # the lamp itself and its first pixels left out
    ring[:105, :] = ring[135:, :] = ring[:, :145] = ring[:, 175:] = False

    def halo(photo: np.ndarray) -> float:  # the ring around the lamp over the far corner
        return float(photo[ring].mean()) - float(photo[10:30, 10:30].mean())

    assert lit[120, 160].min() == 255
    assert abs(halo(plain)) < 3 and halo(lit) > 30


def test_in_low_light_the_median_is_metered_and_the_colour_denoised_away():
    """A night street with a few lamps in the frame: metering its mean would leave the street
    near black (the lamps hold it down); the phone meters the median once the exposure is at
    its longest, as the real night's photos show (median 128 of 255), and at the gain that
    takes the colour is gone, while a day photo keeps it."""
    rng = np.random.default_rng(5)
    street = rng.uniform(10, 40, (240, 320, 3)).astype(np.float32)
    street[..., 2] *= 1.6  # a warm, coloured scene
    street[100:104, 40:280] = 255.0 * 20  # lamp heads and lit windows, far beyond white
    photo, e = expose(street, "night", [0, 3])
    mean_metered, _ = expose(street, "night", [0, 3],
                             PhoneCamera(low_light_percentile=None))
    assert e.time == PhoneCamera().max_exposure
    assert np.median(photo) > np.median(mean_metered) + 30
    assert 80 < np.median(photo) < 170
    hsv = cv2.cvtColor(photo, cv2.COLOR_BGR2HSV)
    assert hsv[..., 1].mean() < 0.05 * 255
    day, e_day = expose(np.minimum(street * 4, 255), "morning", [0, 3])
    assert e_day.gain == 1.0
    assert cv2.cvtColor(day, cv2.COLOR_BGR2HSV)[..., 1].mean() > 0.1 * 255
