"""The six NOCS object categories: ids, names, symmetry and mean sizes.

Conventions (used everywhere in this project):
- Category ids are 1..6 as in NOCS (0 is background); the network's zero-based category index is
  ``id - 1``.
- Canonical object frame: y points up; for the mug the x axis passes through the handle and the
  origin is the middle of the cylinder. The object's box is axis aligned in this frame.
- "Size" means the full box extents along the object's x, y, z, in metres.
- Symmetry vector ``[c0, S_xy, S_xz, S_yz]`` as in the authors' release: ``c0 = 1`` means the
  rotation about y is ambiguous (continuous rotational symmetry); the others flag reflection
  planes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

SymmetryType = Literal["T1", "T2", "T3"]

__all__ = [
    "CATEGORIES",
    "NUM_CATEGORIES",
    "Category",
    "UnknownCategoryError",
    "category_by_id",
    "category_by_name",
    "mean_sizes_m",
    "symmetry_vector",
    "is_rotationally_symmetric",
    "rotationally_symmetric_ids",
]


class UnknownCategoryError(ValueError):
    """A category id or name that is not one of the six NOCS categories."""


@dataclass(frozen=True)
class Category:
    """One NOCS category.

    Attributes:
        id: NOCS id, 1..6.
        name: lower-case name ("bottle", ...).
        symmetry_type: supplementary Tab. 1 type: T1 none, T2 rotational about y, T3 reflection.
        symmetry: ``(c0, S_xy, S_xz, S_yz)`` (for the mug: with the handle visible).
        symmetry_no_handle: the same for a mug whose handle is not visible (else == symmetry).
        mean_size_m: mean full box extents (x, y, z) in metres.
    """

    id: int
    name: str
    symmetry_type: SymmetryType
    symmetry: tuple[int, int, int, int]
    symmetry_no_handle: tuple[int, int, int, int]
    mean_size_m: tuple[float, float, float]

    @property
    def index(self) -> int:
        """Zero-based index (the network's one-hot position)."""
        return self.id - 1


CATEGORIES: tuple[Category, ...] = (
    Category(1, "bottle", "T2", (1, 1, 0, 1), (1, 1, 0, 1), (0.087, 0.220, 0.089)),
    Category(2, "bowl", "T2", (1, 1, 0, 1), (1, 1, 0, 1), (0.165, 0.080, 0.165)),
    Category(3, "camera", "T1", (0, 0, 0, 0), (0, 0, 0, 0), (0.088, 0.128, 0.156)),
    Category(4, "can", "T2", (1, 1, 1, 1), (1, 1, 1, 1), (0.068, 0.146, 0.072)),
    Category(5, "laptop", "T3", (0, 1, 0, 0), (0, 1, 0, 0), (0.346, 0.200, 0.335)),
    Category(6, "mug", "T3", (0, 1, 0, 0), (1, 0, 0, 0), (0.146, 0.083, 0.114)),
)
NUM_CATEGORIES = len(CATEGORIES)

_BY_ID = {c.id: c for c in CATEGORIES}
_BY_NAME = {c.name: c for c in CATEGORIES}


def category_by_id(category_id: int) -> Category:
    """Return the category with NOCS id ``category_id`` (1..6)."""
    try:
        return _BY_ID[int(category_id)]
    except (KeyError, TypeError, ValueError):
        raise UnknownCategoryError(
            f"unknown category id {category_id!r}: expected one of "
            f"{sorted(_BY_ID)} ({', '.join(c.name for c in CATEGORIES)})"
        ) from None


def category_by_name(name: str) -> Category:
    """Return the category called ``name`` (case-insensitive)."""
    try:
        return _BY_NAME[name.strip().lower()]
    except (KeyError, AttributeError):
        raise UnknownCategoryError(
            f"unknown category name {name!r}: expected one of {sorted(_BY_NAME)}"
        ) from None


def mean_sizes_m() -> np.ndarray:
    """Mean box extents of all categories, (6, 3) float32 metres, row i = category index i."""
    return np.array([c.mean_size_m for c in CATEGORIES], dtype=np.float32)


def symmetry_vector(category_id: int, handle_visible: bool = True) -> tuple[int, int, int, int]:
    """The authors' symmetry vector ``(c0, S_xy, S_xz, S_yz)`` of a category.

    Only the mug depends on ``handle_visible``: without a visible handle it is rotationally
    symmetric about y.
    """
    category = category_by_id(category_id)
    return category.symmetry if handle_visible else category.symmetry_no_handle


def is_rotationally_symmetric(category_id: int, handle_visible: bool = True) -> bool:
    """True where the rotation about the object's y axis is ambiguous (``c0 == 1``)."""
    return symmetry_vector(category_id, handle_visible)[0] == 1


def rotationally_symmetric_ids() -> frozenset[int]:
    """Ids of the categories that are always rotationally symmetric about y (bottle, bowl, can)."""
    return frozenset(c.id for c in CATEGORIES if c.symmetry[0] == 1)
