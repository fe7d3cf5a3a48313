"""corepp: an open, fast and honest implementation of CoRe++ (3D shape completion of potato tubers).

The library is importable without any GUI. Modules, each with one job (dependencies point down the list):

- :mod:`corepp.errors`      the one exception type, CoreppError
- :mod:`corepp.arrays`      array type aliases (dtype in the annotation, shape in the docstring)
- :mod:`corepp.camera`      intrinsics and depth <-> point cloud conversion
- :mod:`corepp.layout`      where each file of the public 3DPotatoTwin layout lives
- :mod:`corepp.accel`       bf16 autocast only where the hardware computes it natively
- :mod:`corepp.stream`      frames read in batches, the next batch decoded while this one computes
- :mod:`corepp.bands`       the paper's 13 image bands and 4 size classes, by name
- :mod:`corepp.metrics`     Chamfer distance, precision/recall/F-score, mesh volume, RMSE, shape factors
- :mod:`corepp.canonical`   the one canonical frame of ground truth
- :mod:`corepp.records`     Frame / Tuber records (they read through the readers corepp.data registers)
- :mod:`corepp.data`        lazy readers for the public and the re-organised layout
- :mod:`corepp.synth`       synthetic harvester recordings in the public layout
- :mod:`corepp.preprocess`  the one preprocessing function (training, evaluation, CLI, viewer)
- :mod:`corepp.models`      CoRe++ / CoRe encoders and the DeepSDF decoder
- :mod:`corepp.sdf`         signed-distance samples and shape augmentation
- :mod:`corepp.weights`     safetensors weights with a JSON manifest (and the decoder's loss clamp)
- :mod:`corepp.meshing`     star (ours), hull (paper), mcubes (CoRe), adaptive (ours)
- :mod:`corepp.decode`      latent -> mesh -> volume: the one decode path
- :mod:`corepp.volume_head` latent -> volume without a mesh, tied to one decoder
- :mod:`corepp.baseline`    oriented-box linear regression
- :mod:`corepp.train`       stage 1 (decoder), latent reconstruction, stage 2 (encoders), their epoch loop
- :mod:`corepp.complete`    Completer: the one inference entry point
- :mod:`corepp.resume`      the one resume policy of evaluate and predict
- :mod:`corepp.evaluate`    per-frame table and the paper's summary tables
- :mod:`corepp.interpolate` latent interpolation
- :mod:`corepp.bench`       per-stage timings
- :mod:`corepp.cli`         the ``corepp`` command line, one module per command family

No import cycles, and imports at the top of their module (``tests/test_imports.py`` checks both).
"""

from __future__ import annotations

from corepp.errors import CoreppError

__all__ = ["CoreppError", "__version__"]
__version__ = "0.1.0"
