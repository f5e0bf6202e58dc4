"""Segmenter-like errors of instance masks (pixels; image columns u, rows v).

A learned instance segmenter (Mask R-CNN and the like) rarely returns the exact visible region:
its masks bleed onto the table and onto touching objects, miss a rim, sit a few pixels off,
have ragged outlines and, now and then, stop at a straight edge (an occluder the segmenter
did not see, a box border). :func:`perturb_masks` applies those errors to the exact panoptic
label image of a rendered scene, per instance and at random, and returns what it drew
(:class:`MaskPerturbation`) as ground truth.

Per instance the operations run in this order on its exact mask M:

1. shift by (du, dv) pixels, |du|, |dv| <= ``shift_px`` (pixels shifted out of the image are lost);
2. dilate (radius r, elliptic kernel) or erode (radius r), never both;
3. ragged edges: in the band of +-``ragged_px`` pixels around the outline, pixels are set or
   cleared by a smoothed random field, so the outline wiggles by up to ``ragged_px``;
4. straight cut: the pixels beyond a random straight line (a share ``cut_fraction`` of the mask)
   are removed.

The perturbed masks are then painted in a random order: a mask may take pixels of the table, the
background and of neighbouring objects; a pixel no perturbed mask covers becomes 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gpv_pose_core.data.synth.shapes import SynthError

__all__ = ["MaskErrorConfig", "MaskPerturbation", "perturb_mask", "perturb_masks"]


@dataclass(frozen=True)
class MaskErrorConfig:
    """Probabilities and sizes of the mask errors (pixels). All probabilities 0 = exact masks.

    Attributes:
        dilate_probability: chance that an instance is dilated (onto anything around it).
        dilate_px: (min, max) dilation radius in pixels.
        erode_probability: chance that an instance is eroded (exclusive with dilation).
        erode_px: (min, max) erosion radius in pixels.
        shift_probability: chance that an instance is shifted.
        shift_px: largest |du| and |dv| of a shift in pixels (a shift is never (0, 0)).
        ragged_probability: chance that an instance gets a ragged outline.
        ragged_px: half-width in pixels of the band the outline wiggles in.
        cut_probability: chance that an instance is cut by a straight edge.
        cut_fraction: (min, max) share of the mask's pixels the cut removes.
    """

    dilate_probability: float = 0.0
    dilate_px: tuple[int, int] = (1, 4)
    erode_probability: float = 0.0
    erode_px: tuple[int, int] = (1, 3)
    shift_probability: float = 0.0
    shift_px: int = 3
    ragged_probability: float = 0.0
    ragged_px: int = 2
    cut_probability: float = 0.0
    cut_fraction: tuple[float, float] = (0.1, 0.4)

    @property
    def active(self) -> bool:
        """Whether any error can be drawn."""
        return (
            self.dilate_probability
            + self.erode_probability
            + self.shift_probability
            + self.ragged_probability
            + self.cut_probability
        ) > 0

    def validate(self) -> None:
        """Raise :class:`SynthError` when a field is out of range."""
        for name in ("dilate", "erode", "shift", "ragged", "cut"):
            p = getattr(self, f"{name}_probability")
            if not 0.0 <= p <= 1.0:
                raise SynthError(f"MaskErrorConfig.{name}_probability {p} is not in [0, 1]")
        if self.dilate_probability + self.erode_probability > 1.0 + 1e-12:
            raise SynthError("MaskErrorConfig: dilate_probability + erode_probability > 1")
        for name in ("dilate_px", "erode_px"):
            low, high = getattr(self, name)
            if not 1 <= low <= high:
                raise SynthError(f"MaskErrorConfig.{name} {(low, high)} must be 1 <= min <= max")
        if self.shift_px < 1 or self.ragged_px < 1:
            raise SynthError("MaskErrorConfig.shift_px and ragged_px must be >= 1")
        if not 0.0 < self.cut_fraction[0] <= self.cut_fraction[1] < 1.0:
            raise SynthError(f"MaskErrorConfig.cut_fraction {self.cut_fraction} not in (0, 1)")


@dataclass(frozen=True)
class MaskPerturbation:
    """What was done to one instance's mask (pixels).

    Attributes:
        shift_px: (du, dv) shift, columns and rows.
        morph_px: signed radius: > 0 dilated, < 0 eroded, 0 neither.
        ragged_px: half-width of the ragged band (0 = none).
        cut: None, or (nu, nv, offset): pixels with ``nu * u + nv * v > offset`` were removed
            (a unit normal (nu, nv) and an offset in pixels).
    """

    shift_px: tuple[int, int] = (0, 0)
    morph_px: int = 0
    ragged_px: int = 0
    cut: tuple[float, float, float] | None = None

    @property
    def identity(self) -> bool:
        """True when nothing was changed."""
        return self.shift_px == (0, 0) and self.morph_px == 0 and not self.ragged_px and (
            self.cut is None
        )


def _draw(rng: np.random.Generator, config: MaskErrorConfig) -> tuple[MaskPerturbation, float]:
    """One instance's operations (cut offset still open) and the cut fraction."""
    u = rng.uniform(size=5)
    shift = (0, 0)
    if u[0] < config.shift_probability:
        while shift == (0, 0):
            du, dv = rng.integers(-config.shift_px, config.shift_px + 1, size=2)
            shift = (int(du), int(dv))
    morph = 0
    if u[1] < config.dilate_probability:
        morph = int(rng.integers(config.dilate_px[0], config.dilate_px[1] + 1))
    elif u[1] < config.dilate_probability + config.erode_probability:
        morph = -int(rng.integers(config.erode_px[0], config.erode_px[1] + 1))
    ragged = config.ragged_px if u[2] < config.ragged_probability else 0
    fraction = 0.0
    cut = None
    if u[3] < config.cut_probability:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        fraction = float(rng.uniform(*config.cut_fraction))
        cut = (float(np.cos(angle)), float(np.sin(angle)), 0.0)
    return MaskPerturbation(shift, morph, ragged, cut), fraction


def _shifted(mask: np.ndarray, du: int, dv: int) -> np.ndarray:
    out = np.zeros_like(mask)
    height, width = mask.shape
    src_v = slice(max(0, -dv), min(height, height - dv))
    src_u = slice(max(0, -du), min(width, width - du))
    dst_v = slice(max(0, dv), min(height, height + dv))
    dst_u = slice(max(0, du), min(width, width + du))
    out[dst_v, dst_u] = mask[src_v, src_u]
    return out


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def perturb_mask(
    mask: np.ndarray,
    operations: MaskPerturbation,
    rng: np.random.Generator,
    cut_fraction: float = 0.25,
) -> tuple[np.ndarray, MaskPerturbation]:
    """Apply one instance's operations to its (H, W) bool mask.

    Args:
        mask: (H, W) bool exact mask.
        operations: what to do; ``cut`` gives only the direction (its offset is chosen here so
            that ``cut_fraction`` of the pixels are removed).
        rng: random generator for the ragged field.
        cut_fraction: share of the mask's pixels (after steps 1-3) the cut removes.

    Returns:
        ((H, W) bool perturbed mask, the operations with the cut's offset filled in).
    """
    out = np.asarray(mask, dtype=bool)
    if operations.shift_px != (0, 0):
        out = _shifted(out, *operations.shift_px)
    if operations.morph_px > 0:
        out = cv2.dilate(out.astype(np.uint8), _disc(operations.morph_px)).astype(bool)
    elif operations.morph_px < 0:
        out = cv2.erode(out.astype(np.uint8), _disc(-operations.morph_px)).astype(bool)
    if operations.ragged_px and out.any():
        width = operations.ragged_px
        grown = cv2.dilate(out.astype(np.uint8), _disc(width)).astype(bool)
        shrunk = cv2.erode(out.astype(np.uint8), _disc(width)).astype(bool)
        band = grown & ~shrunk
        field = cv2.GaussianBlur(rng.standard_normal(out.shape), (0, 0), max(width / 1.5, 0.7))
        # Inside the band, a pixel is kept where the field beats its signed distance to the
        # outline (scaled to the band), so the outline moves by up to ``width`` pixels.
        inside = cv2.distanceTransform(out.astype(np.uint8), cv2.DIST_L2, 3)
        outside = cv2.distanceTransform((~out).astype(np.uint8), cv2.DIST_L2, 3)
        signed = np.where(out, inside, -outside) / float(width)
        keep = signed + field / max(float(field[band].std()) if band.any() else 1.0, 1e-12)
        out = shrunk | (band & (keep > 0))
    if operations.cut is not None and out.any():
        nu, nv, _ = operations.cut
        rows, cols = np.nonzero(out)
        projection = nu * cols + nv * rows
        offset = float(np.quantile(projection, 1.0 - cut_fraction))
        out = out.copy()
        out[rows[projection > offset], cols[projection > offset]] = False
        operations = MaskPerturbation(
            operations.shift_px, operations.morph_px, operations.ragged_px, (nu, nv, offset)
        )
    return out, operations


def perturb_masks(
    instances: np.ndarray,
    labels: list[int],
    rng: np.random.Generator,
    config: MaskErrorConfig,
) -> tuple[np.ndarray, dict[int, MaskPerturbation]]:
    """Segmenter-like errors on a panoptic label image.

    Args:
        instances: (H, W) int32 exact labels (0 = none).
        labels: the labels to perturb (the labelled objects).
        rng: random generator (the output is a deterministic function of its state).
        config: error probabilities and sizes.

    Returns:
        ((H, W) int32 perturbed labels, label -> :class:`MaskPerturbation`). Pixels of other
        labels than ``labels`` are left alone unless a perturbed mask covers them.
    """
    config.validate()
    drawn = {label: _draw(rng, config) for label in labels}
    order = [labels[i] for i in rng.permutation(len(labels))]
    out = instances.copy()
    out[np.isin(instances, labels)] = 0
    done: dict[int, MaskPerturbation] = {}
    for label in order:
        operations, fraction = drawn[label]
        exact = instances == label
        mask, done[label] = perturb_mask(exact, operations, rng, fraction)
        out[mask] = label
    return out, {label: done[label] for label in labels}
