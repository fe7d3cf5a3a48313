"""Calibration: synthetic shape statistics per cultivar within the bounds of the real ones."""

from __future__ import annotations

import numpy as np
import pytest

from corepp.synth.report import compare, shape_stats
from corepp.synth.shapes import CULTIVAR_SHAPES, generate_tuber_mesh


@pytest.mark.slow
@pytest.mark.parametrize("cultivar", sorted(CULTIVAR_SHAPES))
def test_quantiles_match_real_statistics(cultivar: str) -> None:
    rng = np.random.default_rng(2024)
    stats = [shape_stats(generate_tuber_mesh(cultivar, rng)) for _ in range(60)]
    failed = [c for c in compare({cultivar: stats}) if not c.ok]
    assert not failed, "\n".join(f"{c.metric} q{c.level}: {c.synthetic:.3f} vs real {c.real:.3f}" for c in failed)
