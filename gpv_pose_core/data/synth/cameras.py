"""Named pinhole camera models for synthetic scenes (intrinsics in pixels, sizes in pixels).

The table holds REAL275's camera and approximations of common RGB-D sensors, with depth aligned to
the colour image as pose pipelines usually feed it (the intrinsics are nominal values derived from
the sensors' published fields of view and resolutions, not a calibration of any one unit):

============================  ===========  ========  ========  =======  =======
name                          size (WxH)   fx        fy        cx       cy
============================  ===========  ========  ========  =======  =======
``real275``                   640 x 480    591.0125  590.1678  322.525  244.111
``d435_640x480``              640 x 480    615.0     615.0     320.0    240.0
``d435_848x480``              848 x 480    610.0     610.0     424.0    240.0
``d435_1280x720``             1280 x 720   920.0     920.0     640.0    360.0
``d455_640x480``              640 x 480    385.0     385.0     320.0    240.0
``d455_1280x720``             1280 x 720   640.0     640.0     640.0    360.0
``kinect_nfov_640x576``       640 x 576    504.0     504.0     321.0    329.0
``kinect_color_1280x720``     1280 x 720   605.0     605.0     639.0    366.0
============================  ===========  ========  ========  =======  =======

``SceneConfig.camera_presets`` names the models a scene draws its camera from (uniformly, one per
scene); the writer then stores each image's camera next to it (``PREFIX_camera.json``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.data.synth.shapes import SynthError

__all__ = ["ALL_CAMERA_PRESETS", "CAMERA_PRESETS", "CameraModel", "camera_preset"]


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: image size and intrinsics in pixels.

    Attributes:
        name: preset name (a key of :data:`CAMERA_PRESETS`).
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels; cx, cy: principal point in pixels (column, row).
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels, as ``SceneConfig.intrinsics`` takes it."""
        return (self.fx, self.fy, self.cx, self.cy)

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (
            float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx))),
            float(np.degrees(2.0 * np.arctan2(self.height / 2.0, self.fy))),
        )


CAMERA_PRESETS: dict[str, CameraModel] = {
    camera.name: camera
    for camera in (
        CameraModel("real275", 640, 480, 591.0125, 590.16775, 322.525, 244.11084),
        CameraModel("d435_640x480", 640, 480, 615.0, 615.0, 320.0, 240.0),
        CameraModel("d435_848x480", 848, 480, 610.0, 610.0, 424.0, 240.0),
        CameraModel("d435_1280x720", 1280, 720, 920.0, 920.0, 640.0, 360.0),
        CameraModel("d455_640x480", 640, 480, 385.0, 385.0, 320.0, 240.0),
        CameraModel("d455_1280x720", 1280, 720, 640.0, 640.0, 640.0, 360.0),
        CameraModel("kinect_nfov_640x576", 640, 576, 504.0, 504.0, 321.0, 329.0),
        CameraModel("kinect_color_1280x720", 1280, 720, 605.0, 605.0, 639.0, 366.0),
    )
}

ALL_CAMERA_PRESETS: tuple[str, ...] = tuple(CAMERA_PRESETS)


def camera_preset(name: str) -> CameraModel:
    """The preset called ``name``.

    Raises:
        SynthError: unknown name (the message lists the known ones).
    """
    try:
        return CAMERA_PRESETS[name]
    except KeyError:
        raise SynthError(
            f"unknown camera preset {name!r}; known: {', '.join(CAMERA_PRESETS)}"
        ) from None
