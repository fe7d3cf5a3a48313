"""The benchmark's comparison never rewards speed bought with accuracy."""

from __future__ import annotations

import pandas as pd
import pytest

from corepp.bench import compare


def test_fastest_row_must_be_no_less_accurate_than_the_paper_path():
    table = pd.DataFrame([
        {"meshing": "hull", "dtype": "float32", "batch": 1, "wall_ms_per_tuber": 240.0, "volume_rmse_ml": 32.0},
        {"meshing": "hull", "dtype": "bfloat16", "batch": 16, "wall_ms_per_tuber": 50.0, "volume_rmse_ml": 40.0},
        {"meshing": "mcubes", "dtype": "bfloat16", "batch": 16, "wall_ms_per_tuber": 96.0, "volume_rmse_ml": 28.0},
        {"meshing": "adaptive", "dtype": "float32", "batch": 1, "wall_ms_per_tuber": 700.0, "volume_rmse_ml": 27.0},
    ])
    paper, fastest, ratio = compare(table)
    assert paper["wall_ms_per_tuber"] == 240.0
    assert fastest["meshing"] == "mcubes"  # the 50 ms row is less accurate and does not count
    assert ratio == pytest.approx(2.5)
