"""Calibration: synthetic shape statistics per cultivar within the bounds of the real ones."""

from __future__ import annotations

import numpy as np
import pytest

from corepp.synth.report import compare, shape_stats
from corepp.synth.shapes import CULTIVAR_SHAPES, generate_tuber_mesh, stratified_size_normals


@pytest.mark.slow
@pytest.mark.parametrize("cultivar", sorted(CULTIVAR_SHAPES))
def test_quantiles_match_real_statistics(cultivar: str) -> None:
    rng = np.random.default_rng(2024)
    sizes = stratified_size_normals(60, rng)
    stats = [shape_stats(generate_tuber_mesh(cultivar, rng, size_normal=sizes[i])) for i in range(60)]
    failed = [c for c in compare({cultivar: stats}) if not c.ok]
    assert not failed, "\n".join(f"{c.metric} q{c.level}: {c.synthetic:.3f} vs real {c.real:.3f}" for c in failed)


@pytest.mark.slow
def test_workers_do_not_change_results(tmp_path) -> None:
    from corepp import layout
    from corepp.synth import SynthConfig, synthesize, tuber_id_for

    base = dict(tubers=2, seed=9, frames_per_tuber=(2, 2), neighbours=(1, 2), progress=False)
    synthesize(tmp_path / "one", SynthConfig(**base, workers=1))
    synthesize(tmp_path / "two", SynthConfig(**base, workers=2))
    assert (tmp_path / "one/ground_truth.csv").read_bytes() == (tmp_path / "two/ground_truth.csv").read_bytes()
    tid = tuber_id_for(9, 1)
    a = sorted(p.name for p in layout.image_dir(tmp_path / "one", tid).iterdir())
    b = sorted(p.name for p in layout.image_dir(tmp_path / "two", tid).iterdir())
    assert a == b and a
    for name in a:
        assert (layout.image_dir(tmp_path / "one", tid) / name).read_bytes() == (
            layout.image_dir(tmp_path / "two", tid) / name
        ).read_bytes()
