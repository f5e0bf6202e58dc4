"""Named data effects and the ``hard`` preset of the synthetic generator.

Each effect is a function ``SceneConfig -> SceneConfig`` that switches one group of options on
(at the strength the ``hard`` split uses); :func:`hard_scene_config` applies all of them:

=============  ===============================================================================
effect         settings
=============  ===============================================================================
``masks``      segmenter-like mask errors per instance: dilation 1-4 px onto anything (30 %),
               erosion 1-3 px (25 %), shift up to 3 px (30 %), ragged outline +-2 px (40 %),
               straight cut removing 10-40 % (10 %)
``occluders``  a post or plank between the camera and each object with probability 0.3
``flying``     flying pixels: half the pixels next to a depth jump > 2 cm mix the two sides
``blobs``      15 irregular holes per megapixel, 8-30 px radius
``stereo``     stereo-like noise: + 4 mm per m^2 of z^2, 80 % correlated over a 3 px Gaussian
``tilt``       every object tilted by up to 20 degrees about a random axis in the table plane
``cameras``    the camera of each scene drawn from all presets of
               :mod:`gpv_pose_core.data.synth.cameras` (REAL275, D435, D455, Azure Kinect)
=============  ===============================================================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable

from gpv_pose_core.data.synth.cameras import ALL_CAMERA_PRESETS
from gpv_pose_core.data.synth.mask_errors import MaskErrorConfig
from gpv_pose_core.data.synth.scene import SceneConfig
from gpv_pose_core.data.synth.sensor_noise import stereo_noise_config
from gpv_pose_core.data.synth.shapes import SynthError

__all__ = ["EFFECTS", "HARD_MASK_ERRORS", "apply_effects", "hard_scene_config"]

HARD_MASK_ERRORS = MaskErrorConfig(
    dilate_probability=0.3,
    dilate_px=(1, 4),
    erode_probability=0.25,
    erode_px=(1, 3),
    shift_probability=0.3,
    shift_px=3,
    ragged_probability=0.4,
    ragged_px=2,
    cut_probability=0.1,
    cut_fraction=(0.1, 0.4),
)


def _masks(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, mask_errors=HARD_MASK_ERRORS)


def _occluders(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, occluder_probability=0.3)


def _flying(config: SceneConfig) -> SceneConfig:
    noise = dataclasses.replace(config.noise, flying_pixel_probability=0.5)
    return dataclasses.replace(config, noise=noise)


def _blobs(config: SceneConfig) -> SceneConfig:
    noise = dataclasses.replace(
        config.noise, blob_holes_per_megapixel=15.0, blob_radius_px=(8, 30)
    )
    return dataclasses.replace(config, noise=noise)


def _stereo(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, noise=stereo_noise_config(config.noise))


def _tilt(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, tilt_max_deg=20.0, tilt_probability=1.0)


def _cameras(config: SceneConfig) -> SceneConfig:
    return dataclasses.replace(config, camera_presets=ALL_CAMERA_PRESETS)


EFFECTS: dict[str, Callable[[SceneConfig], SceneConfig]] = {
    "masks": _masks,
    "occluders": _occluders,
    "flying": _flying,
    "blobs": _blobs,
    "stereo": _stereo,
    "tilt": _tilt,
    "cameras": _cameras,
}


def apply_effects(config: SceneConfig, names: Iterable[str]) -> SceneConfig:
    """``config`` with the named effects of :data:`EFFECTS` switched on.

    Raises:
        SynthError: an unknown effect name.
    """
    for name in names:
        if name not in EFFECTS:
            raise SynthError(f"unknown data effect {name!r}; known: {', '.join(EFFECTS)}")
        config = EFFECTS[name](config)
    return config


def hard_scene_config(base: SceneConfig | None = None) -> SceneConfig:
    """``base`` (defaults if None) with every effect of :data:`EFFECTS` on: the ``hard`` split.

    The sensor-noise effects extend ``base.noise``; with ``base.noise.enabled`` False they have
    no effect.
    """
    return apply_effects(base or SceneConfig(), EFFECTS)
