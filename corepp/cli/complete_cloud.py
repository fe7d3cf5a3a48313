"""``corepp complete-cloud``: the DeepSDF fit (:mod:`corepp.cloud_fit`) on a partial cloud PLY or on a frame.

Given a frame (``<id>_rgb_NNN.png`` of a dataset) it runs exactly what the ``deepsdf`` row of ``corepp
evaluate`` runs (:class:`corepp.complete.Completer` with ``method="deepsdf"``): the frame's filtered partial
cloud, CoRe++'s latent as the start, the frame's belt plane. Given only a cloud PLY it runs the same fit from
the mean latent, with the belt plane where ``--belt-depth-mm`` gives it.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from corepp import layout
from corepp.checks import ArgumentParser, check_output_file, positive_int
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.cloud_fit import CloudFitConfig, check_partial_cloud, fit_partial_cloud, shipped_latent_prior
from corepp.complete import Completer, CompleterConfig, frames_of_rgb
from corepp.data import load_partial_cloud
from corepp.decode import Decoding
from corepp.errors import CoreppError
from corepp.preprocess import check_belt_depth_mm

__all__ = ["cli_main"]


def cli_main(argv: list[str]) -> int:
    """``corepp complete-cloud FILE_pcd_NNN.ply | FRAME_rgb_NNN.png [--out MESH.ply]``: complete a partial cloud
    by fitting the decoder's latent and the tuber's pose to it."""
    p = ArgumentParser(prog="corepp complete-cloud", description=cli_main.__doc__)
    p.add_argument("cloud", type=Path, help="partial cloud PLY in camera coordinates (metres), e.g. <id>_pcd_NNN.ply; "
                   "or a frame <id>_rgb_NNN.png of a dataset (the deepsdf row of corepp evaluate)")
    p.add_argument("--decoder", type=Path, default=None, help="decoder weights (default: the shipped ones)")
    p.add_argument("--out", type=Path, default=None, help="mesh to write (default: FILE_completed.ply)")
    names = add_config_arguments(p, CloudFitConfig, only=("max_iterations", "seed"))
    p.add_argument("--belt-depth-mm", type=float, default=None,
                   help="a PLY's belt depth (camera z, mm) for the belt constraint (default: none; a frame's is "
                        "estimated from its depth image)")
    p.add_argument("--meshing", choices=["star", "adaptive", "hull", "mcubes"], default="star")
    p.add_argument("--camera-frame", action="store_true",
                   help="write the mesh in camera coordinates (default: mesh frame)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's choice)")
    a = p.parse_args(argv)
    check_belt_depth_mm(a.belt_depth_mm, name="--belt-depth-mm")
    if a.threads:
        torch.set_num_threads(a.threads)
    fit_config = replace(CloudFitConfig(), **config_kwargs(a, names))
    # Output path and input first: a bad one must fail before the decoder loads and the fit runs.
    out = check_output_file(a.out or a.cloud.with_name(a.cloud.stem + "_completed.ply"))
    if layout.RGB_PATTERN.match(a.cloud.name):
        mesh, volume_ml = _complete_frame(a, fit_config)
    else:
        mesh, volume_ml = _complete_ply(a, fit_config)
    mesh.export(out)
    print(f"volume_ml {volume_ml:.1f}  mesh {out}")
    return 0


def _complete_frame(a: argparse.Namespace, fit_config: CloudFitConfig):
    """The ``deepsdf`` completion of a dataset frame (what ``corepp evaluate --methods deepsdf`` computes)."""
    frames = frames_of_rgb(a.cloud)
    config = CompleterConfig(method="deepsdf", meshing=a.meshing, dtype=fit_config.dtype, cloud_fit=fit_config,
                             belt_depth_mm=a.belt_depth_mm)
    r = Completer(config, decoder_path=a.decoder).complete(frames[0])
    if not r.ok or r.mesh is None or r.volume_ml is None or r.pose_mesh_to_camera is None:
        raise CoreppError(f"completion failed: {r.reason}", path=a.cloud)
    mesh = r.mesh.copy()
    if a.camera_frame:
        mesh.apply_transform(r.pose_mesh_to_camera)
    return mesh, r.volume_ml


def _complete_ply(a: argparse.Namespace, fit_config: CloudFitConfig):
    points_m, _ = load_partial_cloud(a.cloud)
    check_partial_cloud(points_m, path=a.cloud)
    decoding = Decoding.load(a.decoder, meshing=a.meshing)
    belt_m = a.belt_depth_mm / 1000.0 if a.belt_depth_mm is not None else None
    fit = fit_partial_cloud(decoding.decoder, points_m, config=fit_config,
                            latent_prior=shipped_latent_prior(decoding.manifest), belt_depth_m=belt_m)
    completed = decoding.decode_one(fit.latent)
    if completed.mesh is None or completed.volume_ml is None:
        raise CoreppError(f"completion failed: {completed.reason}", path=a.cloud)
    mesh = completed.mesh.copy()
    if a.camera_frame:
        mesh.apply_transform(fit.pose_mesh_to_camera)
    return mesh, completed.volume_ml
