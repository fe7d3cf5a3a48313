"""corepp: an open, fast and honest implementation of CoRe++ (3D shape completion of potato tubers).

The library is importable without any GUI. Modules, each with one job (dependencies point down the list):

- :mod:`corepp.errors`      the one exception type, CoreppError
- :mod:`corepp.camera`      intrinsics and depth <-> point cloud conversion
- :mod:`corepp.layout`      where each file of the public 3DPotatoTwin layout lives
- :mod:`corepp.data`        lazy readers for the public and the re-organised layout
- :mod:`corepp.synth`       synthetic harvester recordings in the public layout
- :mod:`corepp.metrics`     Chamfer distance, precision/recall/F-score, mesh volume, RMSE, shape factors
- :mod:`corepp.preprocess`  the one preprocessing function (training, evaluation, CLI, viewer)
- :mod:`corepp.models`      CoRe++ / CoRe encoders and the DeepSDF decoder
- :mod:`corepp.sdf`         signed-distance samples and shape augmentation
- :mod:`corepp.weights`     safetensors weights with a JSON manifest
- :mod:`corepp.meshing`     hull (paper), mcubes (CoRe), adaptive (ours)
- :mod:`corepp.baseline`    oriented-box linear regression
- :mod:`corepp.train`       stage 1 (decoder), latent reconstruction, stage 2 (encoders)
- :mod:`corepp.complete`    Completer: the one inference entry point
- :mod:`corepp.evaluate`    per-frame table and the paper's summary tables
- :mod:`corepp.interpolate` latent interpolation
- :mod:`corepp.bench`       per-stage timings
"""

from __future__ import annotations

from corepp.errors import CoreppError

__all__ = ["CoreppError", "__version__"]
__version__ = "0.1.0"
