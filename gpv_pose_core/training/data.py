"""Per-object training samples from a NOCS-layout dataset, and their DataLoader.

Each object of each frame becomes one sample: the object's masked depth is back-projected and
sampled with :func:`gpv_pose_core.sampling.sample_object_points` (camera optical frame, metres),
with its ground truth rotation (object -> camera), translation (m), size (full extents, m),
zero-based category index and handle visibility. Objects that cannot be sampled (too few valid
depth pixels) are left out and counted.

Two sources of points:

- cached (:func:`extract_object_samples` once, then :class:`ObjectSamples` in memory, saved to
  / loaded from an ``.npz``): every object sampled once with ``cache_points`` points; a training
  batch draws ``num_points`` of them without replacement. This makes an epoch cheap.
- on the fly (:class:`FrameObjectSource`): the frame is read and the object sampled again for
  each batch (slower; new point draws every time).

Batches are a pure function of ``(seed, step, rank)``: :class:`StepBatchDataset` is indexed by
the global optimiser step, it picks the samples of that step from a per-epoch permutation
(sharded over ``world_size`` ranks, the job a ``DistributedSampler`` does), subsamples the
points and applies :func:`gpv_pose_core.training.augment.augment` with a generator seeded from the
same
numbers. Resuming at step s therefore gives exactly the batches an uninterrupted run gets, with
any number of DataLoader workers.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from gpv_pose_core.categories import (
    CATEGORIES,
    NUM_CATEGORIES,
    UnknownCategoryError,
    category_by_name,
)
from gpv_pose_core.data.nocs import NocsFrame, list_frames, load_frame
from gpv_pose_core.training.augment import AugmentConfig, augment

__all__ = [
    "TrainDataError",
    "ObjectSamples",
    "extract_object_samples",
    "draw_cached_points",
    "load_or_extract_samples",
    "FrameObjectSource",
    "StepBatchDataset",
    "StepSampler",
    "category_weight_vector",
    "sample_draw_probability",
    "make_train_loader",
]

CACHE_VERSION = 1


class TrainDataError(ValueError):
    """A dataset that gives no usable training samples, or a bad or stale cache file."""


@dataclass
class ObjectSamples:
    """M per-object samples (arrays on the CPU).

    Attributes:
        points: (M, P, 3) float32 metres, camera optical frame.
        rotation: (M, 3, 3) float32 object -> camera.
        translation: (M, 3) float32 metres.
        size: (M, 3) float32 full extents, metres.
        category_index: (M,) int64 zero-based.
        handle_visible: (M,) bool.
        frame_index: (M,) int64 position of the sample's frame in the frame list.
        object_index: (M,) int64 position of the object in its frame's label lists.
        prefixes: the frame list.
        skipped: objects left out because they could not be sampled.
    """

    points: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    category_index: np.ndarray
    handle_visible: np.ndarray
    frame_index: np.ndarray
    object_index: np.ndarray
    prefixes: list[str]
    skipped: int = 0

    def __len__(self) -> int:
        return int(self.category_index.shape[0])

    def save(self, path: str | os.PathLike[str], fingerprint: str) -> None:
        """Write the samples to an ``.npz`` (atomically), tagged with ``fingerprint``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # one per writer: runs sharing a cache path may write it at the same time
        tmp = path.with_name(f"{path.name}.{os.getpid()}-{threading.get_ident()}.tmp.npz")
        try:
            self._write(tmp, fingerprint)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)  # no half-written file left beside the cache
            raise

    def _write(self, tmp: Path, fingerprint: str) -> None:
        np.savez(
            tmp,
            version=np.array(CACHE_VERSION),
            fingerprint=np.array(fingerprint),
            points=self.points,
            rotation=self.rotation,
            translation=self.translation,
            size=self.size,
            category_index=self.category_index,
            handle_visible=self.handle_visible,
            frame_index=self.frame_index,
            object_index=self.object_index,
            prefixes=np.array(self.prefixes, dtype=str),
            skipped=np.array(self.skipped),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str],
             fingerprint: str | None = None) -> ObjectSamples:
        """Read samples written by :meth:`save`.

        Raises:
            TrainDataError: unreadable file, other version, or (when given) another fingerprint.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                if int(data["version"]) != CACHE_VERSION:
                    raise TrainDataError(f"{path}: cache version {int(data['version'])}, "
                                         f"expected {CACHE_VERSION}; delete it to rebuild")
                if fingerprint is not None and str(data["fingerprint"]) != fingerprint:
                    raise TrainDataError(
                        f"{path} was made from other frames or settings; delete it to rebuild"
                    )
                return cls(
                    points=data["points"].astype(np.float32),
                    rotation=data["rotation"].astype(np.float32),
                    translation=data["translation"].astype(np.float32),
                    size=data["size"].astype(np.float32),
                    category_index=data["category_index"].astype(np.int64),
                    handle_visible=data["handle_visible"].astype(bool),
                    frame_index=data["frame_index"].astype(np.int64),
                    object_index=data["object_index"].astype(np.int64),
                    prefixes=[str(p) for p in data["prefixes"]],
                    skipped=int(data["skipped"]),
                )
        except (OSError, KeyError, ValueError) as err:
            if isinstance(err, TrainDataError):
                raise
            raise TrainDataError(f"cannot read the sample cache {path}: {err}") from None


def _frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(frame_index)])


def _sample_frame(root: Path, prefix: str, frame_index: int, num_points: int,
                  min_points: int, seed: int
                  ) -> tuple[list[tuple[int, np.ndarray]], int, NocsFrame]:
    from gpv_pose_core.sampling import SamplingError, depth_to_metres, sample_object_points

    frame = load_frame(root, prefix)  # the image's own camera (PREFIX_camera.json) or the root's
    depth_m = depth_to_metres(frame.depth_mm)
    rng = _frame_rng(seed, frame_index)
    sampled: list[tuple[int, np.ndarray]] = []
    skipped = 0
    for i in range(len(frame.class_ids)):
        try:
            points = sample_object_points(depth_m, frame.object_mask(i), frame.K,
                                          num_points=num_points, min_points=min_points, rng=rng)
        except SamplingError:
            skipped += 1
            continue
        sampled.append((i, points))
    return sampled, skipped, frame


class _FrameJobs(Dataset):
    def __init__(self, root: Path, prefixes: Sequence[str], num_points: int,
                 min_points: int, seed: int) -> None:
        self.root, self.prefixes = root, list(prefixes)
        self.num_points, self.min_points, self.seed = num_points, min_points, seed

    def __len__(self) -> int:
        return len(self.prefixes)

    def __getitem__(self, index: int) -> dict:
        sampled, skipped, frame = _sample_frame(self.root, self.prefixes[index], index,
                                                self.num_points, self.min_points, self.seed)
        keep = [i for i, _ in sampled]
        return {
            "frame_index": index,
            "object_index": np.array(keep, dtype=np.int64),
            "points": (np.stack([p for _, p in sampled]) if sampled
                       else np.zeros((0, self.num_points, 3), np.float32)),
            "rotation": frame.rotations[keep].astype(np.float32),
            "translation": frame.translations[keep].astype(np.float32),
            "size": frame.sizes[keep].astype(np.float32),
            "category_index": frame.class_ids[keep] - 1,
            "handle_visible": frame.handle_visibility[keep],
            "skipped": skipped,
        }


def extract_object_samples(root: str | os.PathLike[str], split: str = "train",
                           cache_points: int = 1028, min_points: int = 50, seed: int = 0,
                           num_workers: int = 0, max_frames: int | None = None,
                           progress: bool = False) -> ObjectSamples:
    """Sample every object of ``ROOT/{split}_list.txt`` once (see module docstring).

    Args:
        root: dataset root (NOCS layout).
        split: list file to read ("train" or "test").
        cache_points: points per object, drawn by ``sample_object_points``.
        min_points: objects with fewer valid depth points are skipped.
        seed: seed of the point draws (frame i uses ``default_rng([seed, i])``).
        num_workers: DataLoader worker processes for reading frames (0: in this process).
        max_frames: use only the first frames of the list.
        progress: show a tqdm bar.

    Raises:
        NocsDataError: a missing or corrupt dataset file.
        TrainDataError: no object could be sampled.
    """
    root = Path(root)
    prefixes = list_frames(root, split)
    if max_frames is not None:
        prefixes = prefixes[:max_frames]
    if not prefixes:
        raise TrainDataError(f"{root}/{split}_list.txt lists no frames")
    jobs = _FrameJobs(root, prefixes, cache_points, min_points, seed)
    loader = DataLoader(jobs, batch_size=None, shuffle=False, num_workers=num_workers,
                        generator=torch.Generator().manual_seed(seed))
    items = iter(loader)
    if progress:
        from tqdm import tqdm

        items = iter(tqdm(loader, desc=f"sampling {split} objects", unit="frame"))
    parts: dict[str, list] = {k: [] for k in ("points", "rotation", "translation", "size",
                                              "category_index", "handle_visible",
                                              "object_index", "frame_index")}
    skipped = 0
    for item in items:
        n = len(item["object_index"])
        skipped += int(item["skipped"])
        for key in parts:
            if key == "frame_index":
                parts[key].append(np.full(n, int(item["frame_index"]), dtype=np.int64))
            else:
                parts[key].append(np.asarray(item[key]))
    total = sum(len(x) for x in parts["object_index"])
    if total == 0:
        raise TrainDataError(
            f"no object of the {len(prefixes)} frames in {root} ({split}) has {min_points} "
            "valid depth points; check the masks and depth images"
        )
    return ObjectSamples(
        points=np.concatenate(parts["points"]).astype(np.float32),
        rotation=np.concatenate(parts["rotation"]).astype(np.float32),
        translation=np.concatenate(parts["translation"]).astype(np.float32),
        size=np.concatenate(parts["size"]).astype(np.float32),
        category_index=np.concatenate(parts["category_index"]).astype(np.int64),
        handle_visible=np.concatenate(parts["handle_visible"]).astype(bool),
        frame_index=np.concatenate(parts["frame_index"]),
        object_index=np.concatenate(parts["object_index"]).astype(np.int64),
        prefixes=prefixes,
        skipped=skipped,
    )


def _fingerprint(root: Path, split: str, prefixes: Sequence[str], cache_points: int,
                 min_points: int, seed: int) -> str:
    h = hashlib.sha256()
    h.update(f"{root.resolve()}|{split}|{cache_points}|{min_points}|{seed}|".encode())
    for p in prefixes:
        h.update(p.encode() + b"\n")
    return h.hexdigest()


def load_or_extract_samples(root: str | os.PathLike[str], split: str,
                            cache_path: str | os.PathLike[str] | None, cache_points: int = 1028,
                            min_points: int = 50, seed: int = 0, num_workers: int = 0,
                            max_frames: int | None = None,
                            progress: bool = False) -> ObjectSamples:
    """The cached samples of ``cache_path`` when they match the dataset and settings; else
    extract them (and write ``cache_path`` when given)."""
    root = Path(root)
    prefixes = list_frames(root, split)
    if max_frames is not None:
        prefixes = prefixes[:max_frames]
    fingerprint = _fingerprint(root, split, prefixes, cache_points, min_points, seed)
    if cache_path is not None and Path(cache_path).exists():
        try:
            return ObjectSamples.load(cache_path, fingerprint)
        except TrainDataError:
            pass  # stale or broken: rebuild below
    samples = extract_object_samples(root, split, cache_points, min_points, seed, num_workers,
                                     max_frames, progress)
    if cache_path is not None:
        samples.save(cache_path, fingerprint)
    return samples


class FrameObjectSource:
    """On-the-fly points: re-reads the frame and re-samples the object for every request.

    Built from an :class:`ObjectSamples` index (which objects exist and their ground truth); the
    cached points are not used.
    """

    def __init__(self, root: str | os.PathLike[str], samples: ObjectSamples,
                 min_points: int = 50) -> None:
        self.root = Path(root)
        self.samples = samples
        self.min_points = min_points

    def points(self, index: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
        """(num_points, 3) float32 fresh points of sample ``index``."""
        from gpv_pose_core.sampling import depth_to_metres, sample_object_points

        prefix = self.samples.prefixes[int(self.samples.frame_index[index])]
        frame = load_frame(self.root, prefix)
        mask = frame.object_mask(int(self.samples.object_index[index]))
        return sample_object_points(depth_to_metres(frame.depth_mm), mask, frame.K,
                                    num_points=num_points, min_points=self.min_points, rng=rng)


def category_weight_vector(category_weights: Mapping[str, float]) -> np.ndarray:
    """Weights (6,) by zero-based category index from a name -> weight mapping (unnamed:
    1.0). Raises TrainDataError for an unknown name or a weight that is negative or not
    finite."""
    weight_by_index = np.ones(NUM_CATEGORIES, dtype=np.float64)
    for name, weight in category_weights.items():
        try:
            category = category_by_name(name)
        except UnknownCategoryError:
            raise TrainDataError(
                f"category_weights: unknown category {name!r}; known: "
                f"{[c.name for c in CATEGORIES]}"
            ) from None
        weight = float(weight)
        if not np.isfinite(weight) or weight < 0:
            raise TrainDataError(f"category_weights: {name} must be a number >= 0, got {weight}")
        weight_by_index[category.id - 1] = weight
    return weight_by_index


def sample_draw_probability(category_index: np.ndarray,
                            category_weights: Mapping[str, float] | None
                            ) -> np.ndarray | None:
    """Per-sample draw probability (M,) giving each category the share ``category_weights``
    asks for (by category name; unnamed categories 1.0), split evenly over its samples.

    None when ``category_weights`` is empty (sample in proportion to the data). Raises
    TrainDataError for an unknown name, a weight that is negative or not finite, or weights
    that leave every present category at zero.
    """
    if not category_weights:
        return None
    weight_by_index = category_weight_vector(category_weights)
    category_index = np.asarray(category_index, dtype=np.int64)
    counts = np.bincount(category_index, minlength=NUM_CATEGORIES).astype(np.float64)
    per_sample = weight_by_index[category_index] / counts[category_index]
    total = per_sample.sum()
    if not total > 0:
        raise TrainDataError("category_weights: every category present in the data has weight 0")
    return per_sample / total


def draw_cached_points(cached: np.ndarray, num_points: int,
                       rng: np.random.Generator) -> np.ndarray:
    """``(B, num_points, 3)`` of each object's cached points ``cached`` ``(B, P, 3)``: without
    repeats where ``num_points <= P`` (a random order per object), else drawn with repeats."""
    count = cached.shape[1]
    if num_points <= count:
        choice = np.argsort(rng.random((cached.shape[0], count)), axis=1)[:, :num_points]
    else:
        choice = rng.integers(0, count, (cached.shape[0], num_points))
    return np.take_along_axis(cached, choice[:, :, None], axis=1)


class StepBatchDataset(Dataset):
    """Map-style dataset whose item ``step`` is the whole (augmented) batch of that step.

    Args:
        samples: the per-object samples.
        batch_size: objects per batch and rank.
        num_points: points per object fed to the network.
        seed: base seed; batches are a function of ``(seed, step, rank)``.
        augment_config: augmentation (None: the defaults; ``enabled=False`` for none).
        rank, world_size: this process's shard of every global batch.
        source: on-the-fly point source; None uses the cached points.
        category_weights: relative share of the batches per category name (categories not
            named: 1.0), e.g. ``{"mug": 2.0}`` gives mugs twice the share of each other
            category whatever their count in the data; each epoch then draws ``len(samples)``
            indices with replacement. None or empty: every sample once per epoch (a shuffle).

    An item is a dict of tensors: points (B, num_points, 3) float32, rotation (B, 3, 3),
    translation (B, 3), size (B, 3), category_index (B,) long, handle_visible (B,) bool,
    sample_index (B,) long.
    """

    def __init__(self, samples: ObjectSamples, batch_size: int, num_points: int, seed: int = 0,
                 augment_config: AugmentConfig | None = None, rank: int = 0,
                 world_size: int = 1, source: FrameObjectSource | None = None,
                 category_weights: Mapping[str, float] | None = None) -> None:
        if batch_size < 1 or num_points < 1:
            raise TrainDataError(f"batch_size and num_points must be >= 1, got {batch_size}, "
                                 f"{num_points}")
        if len(samples) < batch_size * world_size:
            raise TrainDataError(
                f"{len(samples)} samples are fewer than one global batch "
                f"({batch_size} x {world_size} ranks); lower the batch size or add data"
            )
        if not 0 <= rank < world_size:
            raise TrainDataError(f"rank {rank} outside 0..{world_size - 1}")
        self.samples = samples
        self.batch_size = batch_size
        self.num_points = num_points
        self.seed = int(seed)
        self.augment_config = augment_config or AugmentConfig()
        self.rank = rank
        self.world_size = world_size
        self.source = source
        self.steps_per_epoch = len(samples) // (batch_size * world_size)
        self._draw_probability = sample_draw_probability(samples.category_index,
                                                         category_weights)
        self._perm_epoch = -1
        self._perm = np.arange(0)

    def __len__(self) -> int:
        # Indexed by step without a fixed end; a StepSampler bounds it.
        return 2**62

    def sample_indices(self, step: int) -> np.ndarray:
        """Sample indices (B,) of this rank's part of global step ``step``."""
        epoch, position = divmod(int(step), self.steps_per_epoch)
        if epoch != self._perm_epoch:
            rng = np.random.default_rng([self.seed, epoch, 7])
            if self._draw_probability is None:
                self._perm = rng.permutation(len(self.samples))
            else:
                self._perm = rng.choice(len(self.samples), size=len(self.samples),
                                        p=self._draw_probability)
            self._perm_epoch = epoch
        start = (position * self.world_size + self.rank) * self.batch_size
        return self._perm[start:start + self.batch_size]

    def __getitem__(self, step: int) -> dict[str, torch.Tensor]:
        index = self.sample_indices(step)
        rng = np.random.default_rng([self.seed, int(step), self.rank, 1])
        s = self.samples
        if self.source is None:
            points = draw_cached_points(s.points[index], self.num_points, rng)
        else:
            points = np.stack([self.source.points(int(i), self.num_points, rng) for i in index])
        generator = torch.Generator().manual_seed(
            int(np.random.default_rng([self.seed, int(step), self.rank, 2]).integers(2**62))
        )
        out = augment(
            torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            torch.from_numpy(s.rotation[index]),
            torch.from_numpy(s.translation[index]),
            torch.from_numpy(s.size[index]),
            torch.from_numpy(s.category_index[index]),
            torch.from_numpy(s.handle_visible[index]),
            self.augment_config,
            generator,
        )
        return {
            "points": out.points.contiguous(),
            "rotation": out.rotation.contiguous(),
            "translation": out.translation.contiguous(),
            "size": out.size.contiguous(),
            "category_index": torch.from_numpy(s.category_index[index]),
            "handle_visible": torch.from_numpy(s.handle_visible[index]),
            "sample_index": torch.from_numpy(index.astype(np.int64)),
        }


class StepSampler(Sampler[int]):
    """Yields the global steps ``start_step, ..., total_steps - 1``."""

    def __init__(self, start_step: int, total_steps: int) -> None:
        self.start_step = int(start_step)
        self.total_steps = int(total_steps)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.start_step, self.total_steps))

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step)


def make_train_loader(dataset: StepBatchDataset, start_step: int, total_steps: int,
                      num_workers: int = 0, pin_memory: bool = False) -> DataLoader:
    """DataLoader over the steps ``start_step..total_steps-1`` (one batch per step).

    It has its own generator, so starting it does not draw from torch's default generator (the
    network's pooling and dropout draws stay where an uninterrupted run has them).
    """
    return DataLoader(
        dataset,
        batch_size=None,
        sampler=StepSampler(start_step, total_steps),
        num_workers=num_workers,
        pin_memory=pin_memory,
        persistent_workers=False,
        prefetch_factor=2 if num_workers > 0 else None,
        generator=torch.Generator().manual_seed(dataset.seed),
    )

