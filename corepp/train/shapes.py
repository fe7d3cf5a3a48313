"""Ground-truth shapes for stage 1: which meshes are trained on and their SDF samples.

Shapes come from a dataset's tubers (public layout meshes, or the re-organised layout's ``samples.npz``).
Each training tuber contributes its own shape (copy 0) plus ``augment_copies`` augmented copies; the latent
of copy 0 is the encoder's target for that tuber.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from corepp import sdf
from corepp.errors import CoreppError
from corepp.records import Tuber


@dataclass
class ShapeBank:
    """SDF samples of many shapes, packed for fast balanced sampling.

    Attributes:
        names: One name per shape: ``<tuber>`` for copy 0, ``<tuber>#aug<k>`` for augmented copies.
        tuber_ids: The tuber each shape came from.
        pos: (S, M, 4) float32 tensor of (x, y, z, sdf) with sdf >= 0, metres.
        neg: (S, M, 4) float32 tensor with sdf < 0.
    """

    names: list[str]
    tuber_ids: list[str]
    pos: torch.Tensor
    neg: torch.Tensor

    def __len__(self) -> int:
        return len(self.names)

    def draw(self, shape_idx: torch.Tensor, n_per_shape: int, generator: torch.Generator) -> torch.Tensor:
        """Balanced samples for the given shapes: (len(idx) * n_per_shape, 4), half positive, half negative."""
        half = n_per_shape // 2
        m = self.pos.shape[1]
        k = len(shape_idx)
        i_pos = torch.randint(0, m, (k, half), generator=generator)
        i_neg = torch.randint(0, self.neg.shape[1], (k, n_per_shape - half), generator=generator)
        rows = shape_idx[:, None]
        batch = torch.cat([self.pos[rows, i_pos], self.neg[rows, i_neg]], dim=1)
        return batch.reshape(-1, 4)


def pack_samples(named_samples: list[tuple[str, str, sdf.SdfSamples]], *, kept_per_shape: int, seed: int) -> ShapeBank:
    """Pack ``(name, tuber_id, SdfSamples)`` triples into a :class:`ShapeBank` of equal-sized halves.

    Each shape keeps ``kept_per_shape // 2`` positive and negative samples (drawn with a fixed seed; with
    replacement only when a shape has fewer, which is logged in the name list by nothing else: the count of
    distinct samples is what it is and the draw stays balanced).
    """
    rng = np.random.default_rng(seed)
    half = kept_per_shape // 2
    pos, neg, names, ids = [], [], [], []
    for name, tuber_id, samples in named_samples:
        xyzs = np.concatenate([samples.points_m, samples.sdf_m[:, None]], axis=1).astype(np.float32)
        p = xyzs[xyzs[:, 3] >= 0]
        n = xyzs[xyzs[:, 3] < 0]
        if len(p) == 0 or len(n) == 0:
            raise CoreppError(f"shape {name} has no {'inside' if len(n) == 0 else 'outside'} SDF samples")
        pos.append(p[rng.choice(len(p), half, replace=len(p) < half)])
        neg.append(n[rng.choice(len(n), half, replace=len(n) < half)])
        names.append(name)
        ids.append(tuber_id)
    return ShapeBank(
        names=names, tuber_ids=ids, pos=torch.from_numpy(np.stack(pos)), neg=torch.from_numpy(np.stack(neg))
    )


def training_meshes(tubers: list[Tuber]) -> list[tuple[str, trimesh.Trimesh]]:
    """Load the ground-truth meshes of ``tubers`` in the canonical frame (clear error for any that lacks one)."""
    out = []
    for tuber in tqdm(tubers, desc="loading meshes", unit="mesh", leave=False):
        if tuber.mesh_path is None:
            raise CoreppError(f"tuber {tuber.tuber_id} has no ground-truth mesh; cannot train the decoder on it")
        out.append((tuber.tuber_id, tuber.load_mesh()))
    return out


def sample_config(*, samples_per_shape: int, cube_half_m: float) -> sdf.SdfSampleConfig:
    """The SDF sampling of stage 1: ``samples_per_shape`` samples per shape (``samples_kept_per_shape`` of
    the schedule), uniform ones filling the decoder's query cube (or the default cube when that is larger).
    """
    default = sdf.SdfSampleConfig()
    return sdf.SdfSampleConfig(n_samples=samples_per_shape, cube_half_m=max(default.cube_half_m, cube_half_m))


def fits_cube(mesh: trimesh.Trimesh, sample: sdf.SdfSampleConfig) -> bool:
    """Whether ``mesh`` (canonical frame) lies inside the sampling cube of ``sample``."""
    return float(np.abs(np.asarray(mesh.vertices)).max()) < sample.cube_half_m


def cached_samples(
    meshes: list[tuple[str, trimesh.Trimesh]], cache_dir: Path, *, augment_copies: int, seed: int,
    sample: sdf.SdfSampleConfig | None = None,
) -> list[tuple[str, str, sdf.SdfSamples]]:
    """SDF samples of every mesh and its augmented copies, through the on-disk cache of :mod:`corepp.sdf`.

    Args:
        sample: The :class:`corepp.sdf.SdfSampleConfig` (from :func:`sample_config`); None = its defaults.
    """
    sample = sample or sdf.SdfSampleConfig()
    paths = sdf.build_sample_cache(meshes, cache_dir, config=sample, seed=seed, augment_copies=augment_copies)
    per_mesh = 1 + augment_copies
    if len(paths) != len(meshes) * per_mesh:
        raise CoreppError(
            f"SDF cache returned {len(paths)} files for {len(meshes)} meshes x {per_mesh} copies", path=cache_dir
        )
    out = []
    for i, path in enumerate(paths):
        tuber_id = meshes[i // per_mesh][0]
        copy = i % per_mesh
        name = tuber_id if copy == 0 else f"{tuber_id}#aug{copy}"
        out.append((name, tuber_id, sdf.load_samples(path)))
    return out
