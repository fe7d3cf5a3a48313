"""corepp: an open, fast and honest implementation of CoRe++ (3D shape completion of potato tubers).

The library is importable without any GUI. Modules, each with one job:

- :mod:`corepp.camera`   intrinsics and depth <-> point cloud conversion
- :mod:`corepp.layout`   where each file of the public 3DPotatoTwin layout lives
- :mod:`corepp.data`     lazy readers for the public and the re-organised layout
- :mod:`corepp.synth`    synthetic harvester recordings in the public layout
- :mod:`corepp.metrics`  Chamfer distance, precision/recall/F-score, mesh volume, RMSE
"""

from __future__ import annotations

from corepp.errors import CoreppError

__all__ = ["CoreppError", "__version__"]
__version__ = "0.1.0"
