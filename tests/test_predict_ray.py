"""``--engine ray`` gives the local engine's tables: same rows, same numbers (timings excepted).

Slow: each test starts a 2-CPU local Ray cluster itself. Skipped where Ray is not installed
(``pip install 'corepp[ray]'``; the ``test`` extra has it).
"""

from __future__ import annotations

import shutil

import pandas as pd
import pytest
import torch
from test_predict import TIMING, _paths

from corepp.data import open_dataset
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.predict import PredictConfig, predict

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.slow


@pytest.fixture()
def cluster():
    ray.init(num_cpus=2, include_dashboard=False)
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the local engine's thread count, as each actor's (PredictConfig.threads)
    yield
    torch.set_num_threads(before)
    ray.shutdown()


def test_ray_engine_gives_the_local_engines_tables(tiny_assets, tmp_path, cluster):
    root = tmp_path / "recording"
    shutil.copytree(tiny_assets.root, root)
    (root / "ground_truth.csv").unlink()
    tuber_ids = [t.tuber_id for t in open_dataset(root).tubers()][:3]  # 9 frames: a small job for 2 cores
    data = [str(root / "1_rgbd" / "1_image" / i / "*_rgb_*.png") for i in tuber_ids]
    broken = open_dataset(root).frames(tuber_id=tuber_ids[1])[0]
    broken.depth_path.write_bytes(b"not a png")  # a failure row must travel the same way
    runs = {}
    for engine in ("local", "ray"):
        config = PredictConfig(methods=("corepp", "linear"), batch_size=2, shard_frames=4, engine=engine)
        runs[engine] = predict(data, tmp_path / engine, config=config, model_paths=_paths(tiny_assets), progress=False)
    local, distributed = runs["local"], runs["ray"]
    assert len(local.frames) == 2 * 9 and (local.frames["status"] == "failed").sum() == 2
    pd.testing.assert_frame_equal(distributed.frames.drop(columns=TIMING), local.frames.drop(columns=TIMING))
    pd.testing.assert_frame_equal(distributed.tubers, local.tubers)
    assert sorted(p.name for p in (tmp_path / "ray" / "shards").iterdir()) == \
        sorted(p.name for p in (tmp_path / "local" / "shards").iterdir())


def test_evaluate_on_ray_gives_the_local_rows(tiny_assets, tmp_path, cluster):
    tubers = open_dataset(tiny_assets.root).tubers(split="test")
    tables = {}
    for engine in ("local", "ray"):
        config = EvaluateConfig(methods=("corepp", "linear"), chamfer_points=2_000, engine=engine)
        tables[engine] = evaluate(tubers, tmp_path / engine, config=config, model_paths=_paths(tiny_assets),
                                  progress=False)
    keep = [c for c in tables["local"].columns if not c.endswith(tuple(TIMING))]
    pd.testing.assert_frame_equal(tables["ray"][keep], tables["local"][keep])
