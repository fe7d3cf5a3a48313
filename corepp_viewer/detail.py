"""The detailed mesh of a shape that stays on screen, shared by the Latent and Comparison tabs.

Both tabs show a shape at once with the star mesher's mesh (the one every volume in the viewer comes from) and
swap in a finer one when it is ready (README "The viewer", "Detailed meshes where nothing moves"): the adaptive
grid mesher at its default resolution (16 -> 64 cells), which follows the decoder's own surface where the star
surface interpolates 110 ray radii, decimated to the display budget
(:data:`~corepp_viewer.scene.DISPLAY_MAX_FACES` triangles) so a browser without a GPU draws it as fast as the
star mesh it replaces. Only the mesh changes: the volume shown stays the star mesher's.
"""

from __future__ import annotations

import numpy as np
import trimesh

from corepp.complete import Completer
from corepp.meshing import MeshMode
from corepp_viewer.scene import display_mesh

DETAIL_MESHER: MeshMode = "adaptive"  # the detailed shapes' mesher (corepp.meshing), at its default 16 -> 64 cells


def detailed_mesh(completer: Completer, latent: np.ndarray) -> tuple[trimesh.Trimesh | None, str]:
    """The detailed display mesh of ``latent`` decoded by ``completer``, or None with the reason the detailed
    mesher gave (the caller keeps the star mesh then)."""
    decoded = completer.decode(latent, meshing=DETAIL_MESHER)
    if decoded.mesh is None:
        return None, decoded.reason
    return display_mesh(decoded.mesh), ""
