"""``corepp complete FRAME_RGB.png | --data DIR --tuber ID``: the command line of :class:`corepp.complete.Completer`."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from corepp import data
from corepp.checks import ArgumentParser, check_output_dir
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.complete import Completer, CompleterConfig, frames_of_rgb
from corepp.errors import CoreppError
from corepp.records import Frame

__all__ = ["cli_main"]


def cli_main(argv: list[str]) -> int:
    """``corepp complete FRAME_RGB.png | --data DIR --tuber ID``: print the volume and write the mesh."""
    p = ArgumentParser(prog="corepp complete", description=cli_main.__doc__)
    p.add_argument("rgb", nargs="?", type=Path, help="an <id>_rgb_<NNN>.png of a dataset in the public layout")
    p.add_argument("--data", type=Path, help="dataset root (with --tuber)")
    p.add_argument("--tuber", help="complete every frame of this tuber")
    names = add_config_arguments(p, CompleterConfig, only=("method", "meshing", "dtype", "volume"))
    p.add_argument("--out", type=Path, default=None,
                   help="folder for the meshes (PLY; default: the current folder, or no meshes with --volume head)")
    names += add_config_arguments(p, CompleterConfig, only=("belt_depth_mm",))
    a = p.parse_args(argv)
    # Inputs and the output folder are checked before the models load, so a bad --out costs no computation.
    frames = _frames_for_cli(a)
    write_meshes = a.out is not None or a.volume == "mesh"
    a.out = a.out or Path(".")
    if write_meshes:
        check_output_dir(a.out)
    config = replace(CompleterConfig(**config_kwargs(a, names)), build_mesh=write_meshes)
    completer = Completer(config.for_method(config.method))
    if write_meshes:
        a.out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for frame, r in zip(frames, completer.complete_batch(frames)):
        if not r.ok:
            failed += 1
            print(f"{frame.name}: FAILED ({r.reason})")
            continue
        line = f"{frame.name}: volume_ml {r.volume_ml:.1f}  ({r.timings_ms['total']:.0f} ms)"
        if r.volume_head_ml is not None and r.volume_mesh_ml is not None:
            line += f"  (mesh {r.volume_mesh_ml:.1f} ml)"
        if r.mesh is not None and write_meshes:
            path = a.out / f"{frame.name}_{a.method}.ply"
            r.mesh.export(path)
            line += f"  mesh {path}"
        # Warnings (a tuber cut by the image border under-reports its volume) stay on the result's line.
        line += "".join(f"  WARNING: {w}" for w in r.warnings)
        print(line)
    return 1 if failed else 0


def _frames_for_cli(a: argparse.Namespace) -> list[Frame]:
    """The frames the command line names: one rgb file, or every frame of ``--tuber`` in ``--data``."""
    if a.rgb is not None:
        return frames_of_rgb(a.rgb)
    if a.data is None or a.tuber is None:
        raise CoreppError("give an <id>_rgb_<NNN>.png, or --data DIR --tuber ID")
    return data.open_dataset(a.data).frames(tuber_id=a.tuber)
