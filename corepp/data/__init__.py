"""Lazy readers for the public 3DPotatoTwin layout and the re-organised per-tuber layout.

Open a folder, select, then read pixels or meshes only for what you use::

    from corepp.data import open_dataset

    ds = open_dataset("/data/3DPotatoTwin")          # layout auto-detected, no image read
    frames = ds.frames(split="test", require_ground_truth=True)
    images = frames[0].load()                         # rgb HxWx3 uint8, depth_mm HxW uint16, mask HxW bool
    mesh = ds.tuber(frames[0].tuber_id).load_mesh()   # trimesh.Trimesh, metres

Modules, each with one job: :mod:`~corepp.data.dataset` (open, detect, select),
:mod:`~corepp.data.index` (list a folder into records), :mod:`~corepp.data.tables` (the split file,
``mesh_traits.csv``, seasons), :mod:`~corepp.data.images` (read and check a frame's
pixels), :mod:`~corepp.data.geometry` (meshes, points, clouds, poses, SDF samples), :mod:`~corepp.data.ply`
(a strict PLY reader and writer). Every bad input is one :class:`~corepp.errors.CoreppError` naming the file.
The readers take paths; the records (:mod:`corepp.records`) sit below them and read through the readers
registered here.
"""

from __future__ import annotations

from corepp import records
from corepp.data.dataset import Dataset, LayoutName, Split, detect_layout, open_dataset
from corepp.data.geometry import load_mesh, load_partial_cloud, load_points, load_poses, load_sdf_samples
from corepp.data.images import load_frame_images, read_depth_mm, read_mask, read_rgb
from corepp.data.index import read_ground_truth, read_split_json
from corepp.data.ply import read_ply_vertices, write_points_ply
from corepp.data.tables import read_mesh_traits

records.register_readers(records.Readers(frame_images=load_frame_images, mesh=load_mesh, points=load_points))

__all__ = [
    "Dataset",
    "LayoutName",
    "Split",
    "detect_layout",
    "open_dataset",
    "load_frame_images",
    "read_rgb",
    "read_depth_mm",
    "read_mask",
    "load_mesh",
    "load_points",
    "load_partial_cloud",
    "load_poses",
    "load_sdf_samples",
    "read_ply_vertices",
    "write_points_ply",
    "read_ground_truth",
    "read_split_json",
    "read_mesh_traits",
]
