"""Realistic synthetic harvester recordings in the public 3DPotatoTwin layout.

- :mod:`corepp.synth.shapes`     irregular watertight tuber meshes per cultivar (calibrated to real statistics)
- :mod:`corepp.synth.tare`       soil clods and stones
- :mod:`corepp.synth.appearance` skin, tare and belt colours
- :mod:`corepp.synth.pin`        the coloured thumbtack on each tuber
- :mod:`corepp.synth.scene`      belt scene layout and ray-cast rendering
- :mod:`corepp.synth.noise`      D405-like depth noise (incl. lost flanks and silhouette band)
- :mod:`corepp.synth.annotate`   annotator-like polygon masks (with bleed)
- :mod:`corepp.synth.sfm`        the SfM-like frame the ground truth is written in
- :mod:`corepp.synth.writer`     byte-deterministic file writers
- :mod:`corepp.synth.pipeline`   :func:`synthesize`, the whole dataset
- :mod:`corepp.synth.report`     synthetic vs real shape statistics
- :mod:`corepp.synth.real_stats` the real statistics, embedded
"""

from __future__ import annotations

from corepp.synth.config import SynthConfig, SynthSummary
from corepp.synth.pipeline import synthesize, tuber_id_for

__all__ = ["SynthConfig", "SynthSummary", "synthesize", "tuber_id_for"]
