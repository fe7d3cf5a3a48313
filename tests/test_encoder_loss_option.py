"""``--loss l1`` never drops the contrastive term without a word: with a positive weight it is refused."""

from __future__ import annotations

import pytest

from corepp.cli import main
from corepp.errors import CoreppError
from corepp.train.config import encoder_preset
from corepp.train.encoder import check_latent_loss, train_encoder


def test_l1_with_a_contrastive_weight_is_refused_naming_both_options(tmp_path):
    config = encoder_preset("smoke", loss="l1")  # CoRe++'s 0.05 contrastive weight kept
    assert config.w_contrastive > 0
    with pytest.raises(CoreppError, match="--loss l1.*--w-contrastive 0.05"):
        check_latent_loss(config)
    # The library refuses before it reads anything (these paths do not exist).
    with pytest.raises(CoreppError, match="--w-contrastive"):
        train_encoder([], [], tmp_path / "decoder", tmp_path / "latents", tmp_path / "out", config=config)
    # CoRe's recipe (L1 alone) and CoRe++'s (MSE + contrastive) are fine.
    check_latent_loss(encoder_preset("smoke", arch="core"))
    check_latent_loss(encoder_preset("smoke", loss="l1", w_contrastive=0.0))
    check_latent_loss(encoder_preset("smoke"))


def test_cli_refuses_l1_with_contrastive_in_one_line_before_reading_data(tmp_path, capsys):
    code = main(["train-encoder", "--data", str(tmp_path / "missing"), "--decoder", "d", "--latents", "l",
                 "--out", str(tmp_path / "run"), "--loss", "l1"])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1 and "--loss l1" in err and "--w-contrastive" in err
