"""A structured-light / stereo depth-sensor noise model for rendered depth.

Applied to a clean z-depth image (metres) it produces what a RealSense/Kinect-class sensor
returns: axial Gaussian noise that grows with the square of the distance (Nguyen et al. 2012:
sigma = a + b * (z - 0.4 m)^2), slightly smoothed so that neighbouring pixels correlate; pixels
lost at depth discontinuities (the far side of an edge, with random extent), at grazing angles,
beyond the working range and in small random holes; finally quantised to millimetres (uint16).

Options that are off by default (so that existing datasets regenerate bit for bit) make it closer
to what real pipelines deliver:

- stereo-like noise: an extra ``sigma_stereo_per_m2 * z^2`` term (the error of a disparity
  measurement grows with z^2) and a correlated component smoothed by a Gaussian of
  ``correlated_scale_px`` pixels instead of the 3x3 box (blotchy, few-pixel-wide errors);
- flying pixels: pixels next to a depth discontinuity take a value between the two sides
  (``z_near + t (z_far - z_near)``, t uniform), as time-of-flight and stereo matching produce;
- blob holes: larger irregular regions without depth (dark, shiny or textureless patches).

:func:`apply_sensor_noise_details` also returns the masks of these effects (ground truth for
tests); :func:`apply_sensor_noise` returns the depth alone.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from gpv_pose_core.data.synth.shapes import SynthError

__all__ = [
    "NoiseMasks",
    "SensorNoiseConfig",
    "apply_sensor_noise",
    "apply_sensor_noise_details",
    "blob_hole_mask",
    "depth_edges",
    "flying_pixel_range",
    "stereo_noise_config",
]


@dataclass(frozen=True)
class SensorNoiseConfig:
    """Parameters of the depth noise model (metres, degrees, probabilities).

    Attributes:
        enabled: False returns the clean depth, only quantised.
        sigma_base_m: axial noise standard deviation at 0.4 m.
        sigma_quadratic_m: growth of the standard deviation per (z - 0.4 m)^2.
        correlated_fraction: share of the noise variance that is spatially smoothed (3x3 blur).
        edge_threshold_m: depth jump between neighbours that counts as an edge.
        edge_drop_probability: chance that a far-side edge pixel is missing.
        edge_width_px: the missing band extends up to this many pixels from an edge.
        grazing_start_deg: incidence angle where dropping starts (probability rises linearly...).
        grazing_full_deg: ... to 1 at this angle.
        holes_per_megapixel: mean number of small holes per 10^6 pixels.
        hole_radius_px: (min, max) hole radius in pixels.
        min_range_m, max_range_m: the sensor's working range; outside it depth is 0.
        sigma_stereo_per_m2: stereo term: the standard deviation grows by this times z^2
            (metres per square metre of depth; 0 = off).
        correlated_scale_px: 0 = the correlated share is a 3x3 box blur (as before); > 0 = a
            Gaussian blur of this standard deviation in pixels (stereo-like blotches).
        flying_pixel_probability: chance that a pixel next to a depth jump larger than
            ``edge_threshold_m`` (3x3 neighbourhood) takes a value mixing the two sides.
        blob_holes_per_megapixel: mean number of large irregular holes per 10^6 pixels.
        blob_radius_px: (min, max) radius in pixels of the disc a blob hole grows in.
    """

    enabled: bool = True
    sigma_base_m: float = 0.0012
    sigma_quadratic_m: float = 0.0019
    correlated_fraction: float = 0.5
    edge_threshold_m: float = 0.02
    edge_drop_probability: float = 0.6
    edge_width_px: int = 2
    grazing_start_deg: float = 70.0
    grazing_full_deg: float = 85.0
    holes_per_megapixel: float = 60.0
    hole_radius_px: tuple[int, int] = (1, 4)
    min_range_m: float = 0.2
    max_range_m: float = 3.0
    sigma_stereo_per_m2: float = 0.0
    correlated_scale_px: float = 0.0
    flying_pixel_probability: float = 0.0
    blob_holes_per_megapixel: float = 0.0
    blob_radius_px: tuple[int, int] = (8, 30)

    def validate(self) -> None:
        """Raise :class:`SynthError` when an optional-effect field is out of range."""
        if not 0.0 <= self.flying_pixel_probability <= 1.0:
            raise SynthError(
                f"flying_pixel_probability {self.flying_pixel_probability} is not in [0, 1]"
            )
        if self.blob_holes_per_megapixel < 0 or self.sigma_stereo_per_m2 < 0:
            raise SynthError("blob_holes_per_megapixel and sigma_stereo_per_m2 must be >= 0")
        if self.correlated_scale_px < 0:
            raise SynthError(f"correlated_scale_px {self.correlated_scale_px} must be >= 0")
        if not 1 <= self.blob_radius_px[0] <= self.blob_radius_px[1]:
            raise SynthError(f"blob_radius_px {self.blob_radius_px} must be 1 <= min <= max")


def stereo_noise_config(base: SensorNoiseConfig | None = None) -> SensorNoiseConfig:
    """``base`` (default model if None) with stereo-like noise: +4 mm sigma per m^2 of z^2,
    80 % of the variance correlated over a Gaussian of 3 px."""
    return dataclasses.replace(
        base or SensorNoiseConfig(),
        sigma_stereo_per_m2=0.004,
        correlated_fraction=0.8,
        correlated_scale_px=3.0,
    )


@dataclass(frozen=True)
class NoiseMasks:
    """Where the optional effects of :func:`apply_sensor_noise_details` acted, (H, W) bool each.

    Attributes:
        flying: pixels given a value between the near and far side of an edge.
        blob_holes: pixels inside a blob hole (their depth is 0).
    """

    flying: np.ndarray
    blob_holes: np.ndarray

def depth_edges(depth_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """(H, W) bool: pixels on the far side of a depth jump larger than ``threshold_m``.

    A pixel is marked when one of its 4 neighbours is nearer by more than the threshold;
    pixels without depth count as infinitely far.
    """
    z = np.where(depth_m > 0, depth_m, np.inf)
    far = np.zeros(depth_m.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            for shift in (1, -1):
                neighbour = np.roll(z, shift, axis=axis)
                far |= (z - neighbour) > threshold_m
    # np.roll wraps around: the first/last row and column compare with the opposite border.
    far[0, :] = far[-1, :] = False
    far[:, 0] = far[:, -1] = False
    return far & (depth_m > 0)


def flying_pixel_range(depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) nearest and farthest valid depth (metres) of each pixel's 3x3 neighbourhood.

    Pixels without depth (0) are ignored; where no valid neighbour exists both are 0.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = depth > 0
    kernel = np.ones((3, 3), np.uint8)
    near = cv2.erode(np.where(valid, depth, np.inf), kernel, borderType=cv2.BORDER_REPLICATE)
    far = cv2.dilate(np.where(valid, depth, 0.0), kernel, borderType=cv2.BORDER_REPLICATE)
    near = np.where(np.isfinite(near), near, 0.0)
    return near, far


def blob_hole_mask(
    shape: tuple[int, int], count: int, radius_px: tuple[int, int], rng: np.random.Generator
) -> np.ndarray:
    """(H, W) bool union of ``count`` irregular blobs.

    Each blob grows in a disc of random radius R around a random centre: a pixel at distance r
    belongs to it where ``1 - (r / R)^2 + 0.6 * n > 0.5``, with n a unit-variance Gaussian field
    smoothed over R / 3 pixels, so the outline is ragged and the blob may have bays and islands;
    the centre pixel always belongs to it.
    """
    height, width = shape
    holes = np.zeros(shape, dtype=bool)
    for _ in range(int(count)):
        radius = int(rng.integers(radius_px[0], radius_px[1] + 1))
        u0, v0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        side = 2 * radius + 1
        white = rng.standard_normal((side, side))
        field = np.asarray(cv2.GaussianBlur(white, (0, 0), max(radius / 3.0, 0.8)), np.float64)
        field = field / max(float(field.std()), 1e-12)
        dv, du = np.mgrid[-radius : radius + 1, -radius : radius + 1]
        blob = 1.0 - (du**2 + dv**2) / float(radius**2) + 0.6 * field > 0.5
        blob[radius, radius] = True
        rows, cols = dv + v0, du + u0
        inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width) & blob
        holes[rows[inside], cols[inside]] = True
    return holes


def _correlated_noise(white: np.ndarray, config: SensorNoiseConfig) -> np.ndarray:
    """Unit-variance spatially correlated noise from a white (H, W) field."""
    if config.correlated_scale_px <= 0:
        return cv2.blur(white, (3, 3)) * 3.0  # 3x3 box: variance 1/9
    sigma = float(config.correlated_scale_px)
    size = 2 * int(np.ceil(3.0 * sigma)) + 1
    kernel = cv2.getGaussianKernel(size, sigma)
    gain = float(np.sum(kernel**2))  # variance of the 1-D smoothed field; 2-D: gain^2
    smooth = cv2.sepFilter2D(white, -1, kernel, kernel, borderType=cv2.BORDER_REFLECT)
    return smooth / gain


def apply_sensor_noise(
    depth_m: np.ndarray,
    cos_incidence: np.ndarray,
    rng: np.random.Generator,
    config: SensorNoiseConfig | None = None,
) -> np.ndarray:
    """Turn clean rendered depth into sensor-like depth.

    Args:
        depth_m: (H, W) float clean z depth in metres, 0 = no surface.
        cos_incidence: (H, W) |cos| of the incidence angle (from the renderer).
        rng: random generator (the output is a deterministic function of its state).
        config: noise parameters (defaults if None).

    Returns:
        (H, W) uint16 depth in millimetres, 0 = no measurement.
    """
    return apply_sensor_noise_details(depth_m, cos_incidence, rng, config)[0]


def apply_sensor_noise_details(
    depth_m: np.ndarray,
    cos_incidence: np.ndarray,
    rng: np.random.Generator,
    config: SensorNoiseConfig | None = None,
) -> tuple[np.ndarray, NoiseMasks]:
    """:func:`apply_sensor_noise` that also returns where flying pixels and blob holes are.

    The draws of the default model come first and in the same order as before the optional
    effects existed; the optional effects draw only when enabled, so default output is unchanged.
    Flying pixels carry no axial noise (their value is already wrong) and are not dropped as
    edge pixels; holes, blob holes, grazing angles and the range limits still remove them.

    Returns:
        ((H, W) uint16 depth in mm, :class:`NoiseMasks`).
    """
    config = config or SensorNoiseConfig()
    config.validate()
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = depth > 0
    flying = np.zeros(depth.shape, dtype=bool)
    blobs = np.zeros(depth.shape, dtype=bool)
    if config.enabled:
        height, width = depth.shape
        sigma = config.sigma_base_m + config.sigma_quadratic_m * (depth - 0.4) ** 2
        if config.sigma_stereo_per_m2 > 0:
            sigma = sigma + config.sigma_stereo_per_m2 * depth**2
        white = rng.standard_normal(depth.shape)
        smooth = _correlated_noise(rng.standard_normal(depth.shape), config)  # unit variance
        mix = np.sqrt(config.correlated_fraction)
        noise = np.sqrt(1.0 - config.correlated_fraction) * white + mix * smooth
        noisy = depth + sigma * noise
        drop = np.zeros(depth.shape, dtype=bool)
        # Edges: the far side of discontinuities loses a band of random width.
        edges = depth_edges(depth, config.edge_threshold_m)
        if config.edge_width_px > 1:
            kernel = np.ones((3, 3), np.uint8)
            band = cv2.dilate(edges.astype(np.uint8), kernel, iterations=config.edge_width_px - 1)
            edges = band.astype(bool) & (rng.uniform(size=depth.shape) < 0.5) | edges
        edge_drop = edges & (rng.uniform(size=depth.shape) < config.edge_drop_probability)
        # Grazing angles.
        angle_deg = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
        span = max(config.grazing_full_deg - config.grazing_start_deg, 1e-6)
        p_grazing = np.clip((angle_deg - config.grazing_start_deg) / span, 0.0, 1.0)
        drop |= rng.uniform(size=depth.shape) < p_grazing
        # Small holes.
        count = rng.poisson(config.holes_per_megapixel * height * width / 1e6)
        if count:
            holes = np.zeros(depth.shape, dtype=np.uint8)
            centres_u = rng.integers(0, width, size=count)
            centres_v = rng.integers(0, height, size=count)
            radii = rng.integers(config.hole_radius_px[0], config.hole_radius_px[1] + 1, count)
            for u, v, r in zip(centres_u, centres_v, radii, strict=True):
                cv2.circle(holes, (int(u), int(v)), int(r), 1, thickness=-1)
            drop |= holes.astype(bool)
        # Optional effects (their draws come after all of the default model's).
        if config.flying_pixel_probability > 0:
            near, far = flying_pixel_range(depth)
            candidates = valid & (far - near > config.edge_threshold_m)
            flying = candidates & (rng.uniform(size=depth.shape) < config.flying_pixel_probability)
            mixed = near + rng.uniform(size=depth.shape) * (far - near)
            noisy = np.where(flying, mixed, noisy)
        if config.blob_holes_per_megapixel > 0:
            n_blobs = rng.poisson(config.blob_holes_per_megapixel * height * width / 1e6)
            blobs = blob_hole_mask(depth.shape, n_blobs, config.blob_radius_px, rng)
            drop |= blobs
        drop |= edge_drop & ~flying
        valid &= ~drop
        depth = noisy
    valid &= (depth >= config.min_range_m) & (depth <= config.max_range_m)
    depth_mm = np.where(valid, np.rint(depth * 1000.0), 0.0)
    return np.clip(depth_mm, 0, 65535).astype(np.uint16), NoiseMasks(flying & valid, blobs)
