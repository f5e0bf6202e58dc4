"""A structured-light / stereo depth-sensor noise model for rendered depth.

Applied to a clean z-depth image (metres) it produces what a RealSense/Kinect-class sensor
returns: axial Gaussian noise that grows with the square of the distance (Nguyen et al. 2012:
sigma = a + b * (z - 0.4 m)^2), slightly smoothed so that neighbouring pixels correlate; pixels
lost at depth discontinuities (the far side of an edge, with random extent), at grazing angles,
beyond the working range and in small random holes; finally quantised to millimetres (uint16).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SensorNoiseConfig", "apply_sensor_noise", "depth_edges"]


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
    config = config or SensorNoiseConfig()
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = depth > 0
    if config.enabled:
        height, width = depth.shape
        sigma = config.sigma_base_m + config.sigma_quadratic_m * (depth - 0.4) ** 2
        white = rng.standard_normal(depth.shape)
        smooth = cv2.blur(rng.standard_normal(depth.shape), (3, 3)) * 3.0  # unit variance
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
        drop |= edges & (rng.uniform(size=depth.shape) < config.edge_drop_probability)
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
        valid &= ~drop
        depth = noisy
    valid &= (depth >= config.min_range_m) & (depth <= config.max_range_m)
    depth_mm = np.where(valid, np.rint(depth * 1000.0), 0.0)
    return np.clip(depth_mm, 0, 65535).astype(np.uint16)
