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


# --- options are checked before any computation -----------------------------------------------------------


@pytest.mark.parametrize("args, option", [(["--frames", "0"], "--frames"), (["--frames", "-2"], "--frames"),
                                          (["--threads", "-1"], "--threads")])
def test_bad_counts_are_one_line_and_a_nonzero_exit(args, option, capsys, tmp_path):
    from corepp.cli import main

    # The dataset does not exist: had anything been loaded or computed first, the error would be about it.
    code = main(["bench", "--data", str(tmp_path / "missing"), *args])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1 and option in err and "positive integer" in err


# --- FLOP accounting and the batched decoder -----------------------------------------------------------------


def test_decoder_flops_per_query_counts_every_linear_layer():
    from corepp.bench import decoder_flops_per_query
    from corepp.models import DeepSDFDecoder

    dec = DeepSDFDecoder(latent_size=32)
    macs = 35 * 512 + 2 * 512 * 512 + 512 * (512 - 35) + 4 * 512 * 512 + 512 * 1  # layers 0-2, 3, skip + 5-7, out
    assert decoder_flops_per_query(dec) == 2 * macs  # 3.67 MFLOP: the "about 3.7 MFLOP per query"


def test_batched_decoder_sdf_and_star_batch_match_the_per_shape_path():
    import numpy as np
    import torch

    from corepp.meshing import MeshingConfig, StarConfig, mesh_sdf, mesh_sdf_batch
    from corepp.models import DeepSDFDecoder, decoder_batch_sdf, decoder_sdf

    torch.manual_seed(0)
    dec = DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4)
    with torch.no_grad():  # let the latent matter (geometric init zeroes its columns)
        dec.layers[0].parametrizations.weight.original1[:, :8].normal_(0, 0.3)
    latents = np.random.default_rng(0).normal(0, 0.5, size=(3, 8)).astype(np.float32)
    pts = np.random.default_rng(1).uniform(-0.06, 0.06, size=(500, 3)).astype(np.float32)
    idx = np.arange(500) % 3
    batched = decoder_batch_sdf(dec, latents, dtype="float32", batch=128)(pts, idx)
    for k in range(3):
        np.testing.assert_allclose(batched[idx == k], decoder_sdf(dec, latents[k], pts[idx == k]), atol=1e-6)
    config = MeshingConfig.for_learned_sdf("star", clamp_m=0.01, star=StarConfig(fallback="none"))
    together = mesh_sdf_batch(decoder_batch_sdf(dec, latents, dtype="float32"), 3, config=config)
    for k, res in enumerate(together):
        alone = mesh_sdf(lambda p, k=k: decoder_sdf(dec, latents[k], p), config=config)
        assert res.status == alone.status and res.n_queries == alone.n_queries
        if alone.ok:
            np.testing.assert_allclose(res.mesh.vertices, alone.mesh.vertices, atol=1e-6)
