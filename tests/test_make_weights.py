"""``make weights DATA=<dataset>``: training on any dataset in the public layout is one documented command.

The fixture is a dataset in the real layout whose ground truth lies, as the real files' does, in an SfM-like
frame about 0.11 m above the origin (the generator's default); the smoke schedules keep it to minutes.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from corepp import weights
from corepp.data import open_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_make_weights_trains_every_model_on_a_public_layout_dataset(tiny_assets, tmp_path):
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    data = tmp_path / "data"
    shutil.copytree(tiny_assets.root, data)
    gt_centres = [t.load_gt_points(frame="file").mean(axis=0) for t in open_dataset(data).tubers()]
    assert min(c[2] for c in gt_centres) > 0.09  # the GT really is uncentred, as in the real files

    out = tmp_path / "weights"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        ["make", "-C", str(REPO), "weights", f"DATA={data}", f"RUNS={tmp_path / 'runs'}", f"WEIGHTS={out}",
         "DECODER_PRESET=smoke", "ENCODER_PRESET=smoke", "DECODER_EPOCHS=", "ENCODER_EPOCHS=",
         "THREADS=1", "DEVICE=cpu"],
        capture_output=True, text=True, env=env, timeout=1800,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    decoder, manifest = weights.load_model(out / "decoder", expect_architecture="deepsdf-decoder")
    assert manifest["training"]["n_train_tubers"] == len(open_dataset(data).tubers(split="train"))
    # The cube was derived in the canonical frame: it is centred at the origin and tuber-sized, not 0.11 m off.
    assert np.allclose(manifest["query_cube"]["centre_m"], 0.0) and manifest["query_cube"]["half_extent_m"] < 0.1
    for arch in ("corepp", "core"):
        _, enc = weights.load_model(out / f"encoder_{arch}", expect_architecture=f"{arch}-encoder")
        assert enc["preprocess"]["variant"] == arch
        # The encoders regress the paper's targets: latents re-optimised on the complete training shapes.
        assert enc["training"]["targets"]["kind"] == "reconstructed-latents"
    assert (out / "baseline.json").is_file()
