"""Stage 1 / stage 2 training: a tiny run learns, resumes exactly, exports loadable weights."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from corepp import accel, data, weights  # noqa: F401  (corepp.data registers the readers Tuber records use)
from corepp.errors import CoreppError
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.records import Tuber
from corepp.train import decoder as dec
from corepp.train import loop
from corepp.train.augment import colour, geometric
from corepp.train.config import ENCODER_PRESETS, ReconstructConfig, decoder_preset, encoder_preset
from corepp.train.encoder import EncoderTrainResult, _pair_batches, contrastive_loss, prepare_frames
from corepp.train.reconstruct import reconstruct_from_samples


def _tuber(tmp: Path, name: str, radii_m: tuple[float, float, float], split: str) -> Tuber:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.apply_scale(radii_m)
    path = tmp / f"{name}.obj"
    mesh.export(path)
    volume = float(mesh.volume * 1e6)
    return Tuber(tuber_id=name, cultivar="Sayaka", split=split, volume_ml=volume, volume_water_ml=volume,
                 length_mm=None, width_mm=None, depth_mm=None, weight_g=None, mesh_path=path, gt_points_path=None)


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shapes")
    train = [
        _tuber(tmp, f"t{i}", r, "train")
        for i, r in enumerate([(0.045, 0.03, 0.025), (0.035, 0.032, 0.03), (0.05, 0.025, 0.022)])
    ]
    val = [_tuber(tmp, "v0", (0.04, 0.03, 0.026), "val")]
    return train, val


@pytest.fixture(scope="module")
def trained(shapes, tmp_path_factory):
    train, val = shapes
    out = tmp_path_factory.mktemp("run")
    config = decoder_preset("smoke")
    return dec.train_decoder(train, val, out, config=config, cache_dir=out / "cache"), config


def test_decoder_loss_decreases_and_exports(trained, shapes):
    result, _ = trained
    losses = [h["loss"] for h in result.history]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    assert any("val_chamfer_mm" in h for h in result.history)
    model, manifest = weights.load_model(result.decoder_path, expect_architecture="deepsdf-decoder")
    assert manifest["query_cube"]["half_extent_m"] >= 0.05  # holds the largest training shape (50 mm)
    # the precision that really ran is recorded, not just the config's "bf16 where native" wish
    assert manifest["training"]["precision"] == accel.precision("cpu", bf16=manifest["training"]["schedule"]["bf16"])
    lat, lat_manifest = weights.load_tensors(result.latents_path)
    assert lat_manifest["tuber_ids"] == [t.tuber_id for t in shapes[0]]
    assert lat["latents"].shape == (3, model.latent_size)


def _interrupt_after_second_checkpoint(monkeypatch, run) -> None:
    """Run ``run()`` until its 2nd checkpoint is saved, then stop it as a lost machine would (the checkpoint
    written, nothing after it); the real ``save_checkpoint`` is back afterwards."""
    calls = {"n": 0}
    real_save = loop.save_checkpoint

    def interrupting_save(path, state):
        real_save(path, state)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop, "save_checkpoint", interrupting_save)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.setattr(loop, "save_checkpoint", real_save)


def test_decoder_resume_matches_uninterrupted_run(shapes, tmp_path, monkeypatch):
    train, val = shapes
    config = decoder_preset("smoke", epochs=4, val_every=100)
    full = dec.train_decoder(train, [], tmp_path / "full", config=config, cache_dir=tmp_path / "cache")

    _interrupt_after_second_checkpoint(  # the machine went away after epoch 2's checkpoint
        monkeypatch,
        lambda: dec.train_decoder(train, [], tmp_path / "resumed", config=config, cache_dir=tmp_path / "cache"))
    resumed = dec.train_decoder(train, [], tmp_path / "resumed", config=config, cache_dir=tmp_path / "cache")
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in full.history], rel=1e-6)
    a, _ = weights.load_tensors(full.latents_path)
    b, _ = weights.load_tensors(resumed.latents_path)
    assert torch.allclose(a["latents"], b["latents"])


def test_checkpoint_of_other_config_is_refused(shapes, tmp_path):
    train, _ = shapes
    config = decoder_preset("smoke", epochs=1, val_every=100)
    dec.train_decoder(train, [], tmp_path, config=config, cache_dir=tmp_path / "cache")
    with pytest.raises(CoreppError, match="checkpoint"):
        dec.train_decoder(train, [], tmp_path, config=replace(config, lr_decoder=1e-3), cache_dir=tmp_path / "cache")


def test_reconstruction_fits_better_than_the_mean_shape(trained, shapes):
    from corepp.train.shapes import cached_samples, training_meshes

    result, config = trained
    model, _ = weights.load_model(result.decoder_path)
    samples = [
        s for _, _, s in cached_samples(training_meshes(shapes[1]), result.out_dir / "cache", augment_copies=0, seed=0)
    ]
    cfg = ReconstructConfig(iterations=40, lr_decay_at=30, samples_per_iter=2048)
    _, fitted = reconstruct_from_samples(model, samples, config=cfg, show_progress=False)
    _, mean_shape = reconstruct_from_samples(
        model, samples, config=replace(cfg, iterations=1, lr=0.0), show_progress=False
    )
    assert fitted[0] < mean_shape[0]


def test_reconstruction_groups_and_warm_start(trained, shapes):
    """Shapes fitted one group at a time get the fit they get together (the latents are independent; only the
    sampled points differ), and a warm start from fitted latents keeps their fit where a zero start does not
    reach it in the same few iterations (what ``corepp reconstruct --init-latents`` relies on)."""
    from corepp.train.shapes import cached_samples, training_meshes

    result, _ = trained
    model, _ = weights.load_model(result.decoder_path)
    samples = [s for _, _, s in cached_samples(training_meshes(shapes[0]), result.out_dir / "cache",
                                               augment_copies=0, seed=0)]
    assert len(samples) >= 3
    cfg = ReconstructConfig(iterations=40, lr_decay_at=30, samples_per_iter=2048)
    z_all, loss_all = reconstruct_from_samples(model, samples, config=cfg, show_progress=False)
    z_one, loss_one = reconstruct_from_samples(model, samples, config=replace(cfg, shapes_per_batch=1),
                                               show_progress=False)
    assert z_all.shape == z_one.shape == (len(samples), model.latent_size)
    np.testing.assert_allclose(loss_one, loss_all, rtol=0.25)
    short = replace(cfg, iterations=3, lr_decay_at=3, lr=0.01)
    _, warm = reconstruct_from_samples(model, samples, config=short, init=z_all, show_progress=False)
    _, cold = reconstruct_from_samples(model, samples, config=short, show_progress=False)
    assert warm.mean() < cold.mean()
    with pytest.raises(CoreppError, match="starting latents have shape"):
        reconstruct_from_samples(model, samples, config=short, init=z_all[:1], show_progress=False)


def test_init_latents_follow_the_tubers_and_name_the_missing(shapes, tmp_path):
    """``--init-latents``: each tuber starts from its own row, whatever the file's order; a tuber without one
    is an error naming it, not a silent zero start."""
    from corepp.cli.train import _starting_latents

    train, _ = shapes
    rows = torch.arange(3 * 32, dtype=torch.float32).reshape(3, 32)
    weights.save_tensors(tmp_path / "lat", {"latents": rows}, manifest={"tuber_ids": ["t2", "t0", "t1"]})
    got = _starting_latents(tmp_path / "lat", train)
    np.testing.assert_array_equal(got, rows.numpy()[[1, 2, 0]])
    weights.save_tensors(tmp_path / "part", {"latents": rows[:2]}, manifest={"tuber_ids": ["t2", "t0"]})
    with pytest.raises(CoreppError, match="1 of 3 tubers have no latent to start from .*t1"):
        _starting_latents(tmp_path / "part", train)


def test_decoder_validation_and_the_completer_give_identical_volumes(trained, shapes, monkeypatch):
    """The decoder stage validates with the Completer's decode path: the same latent gives the same mesh volume
    and query count from both (the exported decoder's manifest carries the training cube and clamp)."""
    from corepp.cloud_fit import CloudFitConfig
    from corepp.complete import Completer, CompleterConfig
    from corepp.decode import manifest_cube
    from corepp.train.shapes import sample_config

    result, config = trained
    model, manifest = weights.load_model(result.decoder_path, expect_architecture="deepsdf-decoder")
    cube = manifest_cube(manifest)
    val = dec._ValidationSet.build(shapes[1], result.out_dir / "cache", config=config,
                                   sample=sample_config(samples_per_shape=config.samples_kept_per_shape,
                                                        cube_half_m=cube.half_extent_m))
    seen = []
    real = dec.decode_val_latents
    monkeypatch.setattr(dec, "decode_val_latents", lambda *a: seen.append((a[1], real(*a))) or seen[-1][1])
    val.evaluate(model, cube, config=config)
    (latents, decoded), = seen
    dtype = "auto" if config.bf16 else "float32"
    completer = Completer(CompleterConfig(method="deepsdf", meshing=config.val_meshing, dtype=dtype,
                                          cloud_fit=CloudFitConfig(encoder_start=False)),
                          decoder_path=result.decoder_path)
    assert len(decoded) == len(shapes[1])
    for z, d in zip(latents, decoded):
        c = completer.decode(z)
        assert (c.status, c.volume_ml, c.n_queries) == (d.status, d.volume_ml, d.n_queries)


def test_contrastive_loss_attracts_same_and_repels_different_tubers():
    ids = torch.tensor([0, 0, 1, 1])
    far = torch.tensor([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [5.0, 0.0]])
    assert float(contrastive_loss(far, ids, margin=0.5)) == pytest.approx(0.0, abs=1e-5)
    close = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.1, 0.0], [1.1, 0.0]])
    assert float(contrastive_loss(close, ids, margin=0.5)) > 0.5


def test_contrastive_sum_is_the_papers_form_over_all_pairs():
    # The paper (and the reference's hinge-embedding loss, margin 0.5) sums over every ordered pair of the
    # batch; the averaged form divides each term by its pair count (12 same + 132 different pairs at batch 12).
    g = torch.Generator().manual_seed(0)
    z = torch.randn(12, 32, generator=g) * 0.05
    ids = torch.arange(6).repeat_interleave(2)
    dist = torch.cdist(z, z)
    same = (ids[:, None] == ids[None, :]) & ~torch.eye(12, dtype=torch.bool)
    diff = ids[:, None] != ids[None, :]
    expected = dist[same].sum() + torch.relu(0.5 - dist[diff]).sum()
    assert float(contrastive_loss(z, ids, margin=0.5)) == pytest.approx(float(expected), rel=1e-4)
    mean = float(contrastive_loss(z, ids, margin=0.5, reduction="mean"))
    assert mean == pytest.approx(float(dist[same].mean() + torch.relu(0.5 - dist[diff]).mean()), rel=1e-4)
    assert float(expected) / mean > 10  # the averaged form is one to two orders of magnitude weaker at batch 12
    assert encoder_preset("paper").contrastive_reduction == "sum"
    assert encoder_preset("paper").contrastive_margin == 0.5


def test_pair_batches_use_every_frame_in_same_tuber_pairs():
    rng = np.random.default_rng(0)
    tuber_index = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    batches = _pair_batches(tuber_index, 4, rng)
    used = np.concatenate(batches)
    assert set(used.tolist()) == set(range(len(tuber_index)))
    for b in batches:
        for i in range(0, len(b), 2):
            assert tuber_index[b[i]] == tuber_index[b[i + 1]]


def test_geometric_augmentation_keeps_channels_aligned():
    gen = torch.Generator().manual_seed(0)
    x = torch.zeros(3, 4, 64, 64)
    x[:, :, 10:30, 20:50] = torch.rand(3, 1, 20, 30)  # the same pattern in all channels
    y = geometric(x, gen, rotate_deg=45.0, flip=True)
    for c in range(1, 4):
        assert torch.equal(y[:, 0], y[:, c])
    assert not torch.equal(x, y)


def test_colour_jitter_touches_rgb_only_and_keeps_background_black():
    gen = torch.Generator().manual_seed(1)
    x = torch.zeros(2, 4, 16, 16)
    x[:, :3, 4:12, 4:12] = 0.5
    x[:, 3, 4:12, 4:12] = 0.7
    y = colour(x, gen, brightness=0.5, saturation=0.5, hue=0.1)
    assert torch.equal(y[:, 3], x[:, 3])
    assert torch.all(y[:, :3, :4] == 0)
    assert not torch.allclose(y[:, :3, 4:12, 4:12], x[:, :3, 4:12, 4:12])


def test_encoder_without_validation_keeps_the_last_epoch(tiny_assets, tmp_path):
    from corepp.data import open_dataset
    from corepp.train.config import encoder_preset
    from corepp.train.encoder import train_encoder

    run = tiny_assets.root.parent / "run" / "decoder"
    frames = open_dataset(tiny_assets.root).frames(split="train")
    out = train_encoder(frames, [], run / "decoder", run / "train_latents", tmp_path, config=encoder_preset("smoke"))
    assert out.best_epoch == 1  # no val split: nothing to select on, the latest epoch is exported
    assert out.encoder_path == tmp_path / "encoder_corepp" and out.out_dir == tmp_path
    assert [r["epoch"] for r in out.history] == [0, 1]
    model, manifest = weights.load_model(out.encoder_path, expect_architecture="corepp-encoder")
    assert manifest["training"]["best_epoch"] == out.best_epoch
    assert manifest["validation"].keys() == out.validation.keys()  # the result says what the manifest records
    assert out.preprocess_failures == 0
    assert manifest["training"]["n_train_frames"] == min(len(frames), 2 * len({f.tuber_id for f in frames}))
    assert manifest["preprocess"]["variant"] == "corepp"
    assert manifest["training"]["precision"] in ("float32", "bfloat16")


def test_latent_init_std_sets_the_starting_spread_of_the_codes(shapes, tmp_path):
    """The cpu preset starts the latents near zero; with the latent lr at 0 the exported codes are the init."""
    train, val = shapes
    spreads = {}
    for init in (1.0, 0.1):
        config = replace(decoder_preset("smoke"), epochs=1, lr_latent=0.0, latent_init_std=init, val_every=1000)
        result = dec.train_decoder(train, val, tmp_path / f"run{init}", config=config, cache_dir=tmp_path / "cache")
        lat, _ = weights.load_tensors(result.latents_path)
        spreads[init] = float(lat["latents"].float().std())
    assert spreads[0.1] < 0.2 * spreads[1.0], spreads
    cpu = decoder_preset("cpu")
    # The cpu preset gives each latent about the paper's total travel (lr x updates) in its 30 epochs.
    paper = decoder_preset("paper")
    assert 0.5 < (cpu.lr_latent * cpu.epochs) / (paper.lr_latent * paper.epochs) < 2.0


def test_encoder_weight_averaging_is_exported_and_resumes_exactly(tiny_assets, tmp_path, monkeypatch):
    # --ema-decay: what is validated and exported is the moving average, not the last step's weights, and an
    # interrupted run resumes to the same average.
    from corepp.data import open_dataset
    from corepp.train.checkpoint import load_checkpoint
    from corepp.train.config import encoder_preset
    from corepp.train.encoder import train_encoder

    run = tiny_assets.root.parent / "run" / "decoder"
    frames = open_dataset(tiny_assets.root).frames(split="train")
    config = encoder_preset("smoke", epochs=3, ema_decay=0.5)

    def trained(out):
        return train_encoder(frames, [], run / "decoder", run / "train_latents", out, config=config)

    full = trained(tmp_path / "full")
    exported, _ = weights.load_model(tmp_path / "full" / "best" / "encoder_corepp")
    state = load_checkpoint(tmp_path / "full" / "checkpoint.pt")["state"]
    for name, value in exported.state_dict().items():
        assert torch.equal(value, state["ema"][f"module.{name}"])
    assert not all(torch.equal(v, state["encoder"][k]) for k, v in exported.state_dict().items())

    _interrupt_after_second_checkpoint(monkeypatch, lambda: trained(tmp_path / "resumed"))
    resumed = trained(tmp_path / "resumed")
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in full.history], rel=1e-6)
    again, _ = weights.load_model(tmp_path / "resumed" / "best" / "encoder_corepp")
    for name, value in exported.state_dict().items():
        assert torch.allclose(value, again.state_dict()[name])


def test_an_averaging_decay_of_one_is_refused():
    from corepp.train.config import encoder_preset

    with pytest.raises(CoreppError, match="--ema-decay"):
        encoder_preset("cpu", ema_decay=1.0)


@pytest.mark.parametrize("name", ["cpu", "cpu-long"])
def test_scaled_encoder_presets_end_at_the_paper_learning_rate(name):
    """A shortened schedule must not stop at a larger (or far smaller) lr than the paper's 100 epochs reach."""
    paper, short = encoder_preset("paper"), encoder_preset(name)
    assert short.epochs < paper.epochs
    end_paper = paper.lr * paper.lr_gamma ** paper.epochs
    end_short = short.lr * short.lr_gamma ** short.epochs
    assert end_short == pytest.approx(end_paper * short.lr / paper.lr, rel=1e-6)
    # everything but the schedule is the paper's: loss, augmentation, batch size
    # (the cpu presets average the contrastive term instead of summing it: see ENCODER_PRESETS and the README)
    same = ("loss", "w_mse", "w_contrastive", "contrastive_margin", "batch_size", "rotate_deg", "flip",
            "brightness", "saturation", "hue")
    assert all(getattr(short, f) == getattr(paper, f) for f in same)
    assert set(ENCODER_PRESETS) >= {"paper", "cpu", "cpu-long", "smoke"}


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], ("mse", 0.05)),  # CoRe++: the paper's MSE + 0.05 contrastive
        (["--loss", "l1", "--w-contrastive", "0"], ("l1", 0.0)),  # the loss ablation
        (["--arch", "core"], ("l1", 0.0)),  # CoRe: L1
        (["--arch", "core", "--loss", "mse", "--w-contrastive", "0.1"], ("mse", 0.1)),
    ],
)
def test_train_encoder_cli_loss_flags_reach_the_config(tiny_assets, tmp_path, monkeypatch, capsys, argv, expected):
    import corepp.cli.train as cli
    from corepp.cli.train import train_encoder_main

    seen = {}

    def fake_train_encoder(train_frames, val_tubers, decoder_path, latents_path, out_dir, *, config, data_note, device,
                           preprocess_config, init_from, train_volumes_ml, volume_head_path):
        seen["config"] = config
        assert init_from is None
        assert train_volumes_ml is None and volume_head_path is None  # no volume term: nothing read for it
        return EncoderTrainResult(out_dir=out_dir, encoder_path=out_dir / "x", best_epoch=3,
                                  validation={"val_volume_rmse_ml": 12.5, "val_failures": 1}, history=[],
                                  seconds=0.04, preprocess_failures=2)

    monkeypatch.setattr(cli, "train_encoder", fake_train_encoder)
    code = train_encoder_main(["--data", str(tiny_assets.root), "--decoder", "d", "--latents", "l",
                               "--out", str(tmp_path), *argv])
    assert code == 0
    assert (seen["config"].loss, seen["config"].w_contrastive) == expected
    # The command prints the result it got: where the encoder went, its epoch and validation, the failures.
    printed = json.loads(capsys.readouterr().out)
    assert printed == {"encoder": str(tmp_path / "x"), "best_epoch": 3, "val_volume_rmse_ml": 12.5,
                       "val_failures": 1, "seconds": 0.0, "preprocess_failures": 2}


def _recording_train_encoder(monkeypatch, out_dir: Path) -> dict:
    """Replace the CLI's ``train_encoder`` by a stub that records what it was given (``train_frames`` and the
    keyword arguments) and returns an empty result: the CLI tests check what reaches training, not training."""
    import corepp.cli.train as cli

    seen: dict = {}

    def fake(train_frames, val_tubers, *args, **kwargs):
        seen.update(kwargs, train_frames=train_frames)
        return EncoderTrainResult(out_dir=out_dir, encoder_path=out_dir / "x", best_epoch=0, validation={},
                                  history=[], seconds=0.0, preprocess_failures=0)

    monkeypatch.setattr(cli, "train_encoder", fake)
    return seen


def test_train_encoder_cli_lr_reaches_the_config_and_a_zero_lr_is_refused(tiny_assets, tmp_path, monkeypatch,
                                                                           capsys):
    from corepp.cli.train import train_encoder_main

    seen = _recording_train_encoder(monkeypatch, tmp_path)
    common = ["--data", str(tiny_assets.root), "--decoder", "d", "--latents", "l", "--out", str(tmp_path)]
    assert train_encoder_main([*common, "--lr", "5e-5", "--epochs", "4"]) == 0
    assert seen["config"] == encoder_preset("cpu", lr=5e-5, epochs=4)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        train_encoder_main([*common, "--lr", "0"])
    assert exc.value.code != 0
    assert "--lr" in capsys.readouterr().err


def test_train_encoder_cli_w_volume_passes_the_volumes_and_the_shipped_head(tiny_assets, tmp_path, monkeypatch):
    from corepp.cli.train import train_encoder_main
    from corepp.data import open_dataset

    seen = _recording_train_encoder(monkeypatch, tmp_path)
    common = ["--data", str(tiny_assets.root), "--decoder", "d", "--latents", "l", "--out", str(tmp_path)]
    assert train_encoder_main(common) == 0
    assert seen["train_volumes_ml"] is None and seen["volume_head_path"] is None  # off by default (the paper)
    assert train_encoder_main([*common, "--w-volume", "0.5"]) == 0
    assert seen["config"].w_volume == 0.5
    train = open_dataset(tiny_assets.root).tubers(split="train")
    assert seen["train_volumes_ml"] == {t.tuber_id: t.volume_ml for t in train}
    assert seen["volume_head_path"] == weights.assets_dir() / "volume_head"
    assert train_encoder_main([*common, "--w-volume", "0.5", "--volume-head", str(tmp_path / "h")]) == 0
    assert seen["volume_head_path"] == tmp_path / "h"


def test_train_encoder_warns_of_table_rows_without_frames(tiny_assets, tmp_path, monkeypatch, capsys):
    # A training set that lost tubers (a folder not copied, a broken link) must not train on fewer tubers than
    # its ground_truth.csv names without a word.
    import shutil

    import pandas as pd

    from corepp.cli.train import train_encoder_main

    root = tmp_path / "data"
    shutil.copytree(tiny_assets.root, root)
    gt = pd.read_csv(root / "ground_truth.csv", dtype=str, keep_default_na=False)
    extra = gt[gt["split"] == "train"].iloc[:1].copy()
    extra[["label", "unique_id"]] = "lost-1"
    pd.concat([gt, extra]).to_csv(root / "ground_truth.csv", index=False)
    seen = _recording_train_encoder(monkeypatch, tmp_path)
    assert train_encoder_main(["--data", str(root), "--decoder", "d", "--latents", "l", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "warning: 1 tuber(s) of split 'train'" in err and "are not trained on: lost-1" in err
    trained = {f.tuber_id for f in seen["train_frames"]}
    assert "lost-1" not in trained and trained


def test_shortened_presets_keep_their_milestones_at_the_same_fractions():
    # `--epochs N` alone must not leave the paper's milestones behind: the decoder's lr halving and code
    # regulariser ramp scale with the epochs, the encoder's decay still ends at the preset's final lr.
    full, short = decoder_preset("cpu"), decoder_preset("cpu", epochs=12)
    assert short.lr_halve_every / short.epochs == pytest.approx(full.lr_halve_every / full.epochs, rel=0.15)
    assert decoder_preset("cpu", epochs=12, lr_halve_every=7).lr_halve_every == 7
    enc_full, enc_short = encoder_preset("cpu"), encoder_preset("cpu", epochs=8)
    assert enc_short.lr_gamma ** 8 == pytest.approx(enc_full.lr_gamma ** enc_full.epochs, rel=1e-9)


def test_a_lower_starting_lr_keeps_the_presets_final_rate_and_never_rises():
    # A fine-tune (`--init-from`) restarting at the preset's 3e-4 undoes what it starts from; `--lr` lowers the
    # start and the decay is rescaled so the run still ends at the preset's final rate.
    full = encoder_preset("cpu")
    final = full.lr * full.lr_gamma ** full.epochs
    fine = encoder_preset("cpu", lr=1e-4, epochs=8)
    assert (fine.lr, fine.epochs) == (1e-4, 8)
    assert fine.lr * fine.lr_gamma ** 8 == pytest.approx(final, rel=1e-9)
    assert encoder_preset("cpu", lr=full.lr) == full  # the preset's own values change nothing
    below = encoder_preset("cpu", lr=final / 2)
    assert below.lr_gamma == 1.0  # constant, not rising back to the final rate
    assert encoder_preset("cpu", lr=1e-4, lr_gamma=0.9).lr_gamma == 0.9  # an explicit decay wins


def test_decoder_init_from_starts_from_saved_weights_with_fresh_latents(trained, shapes, tmp_path):
    from corepp.errors import CoreppError
    from corepp.models import DeepSDFDecoder
    from corepp.train.init_from import init_decoder_from

    result, config = trained
    source, source_manifest = weights.load_model(result.decoder_path, expect_architecture="deepsdf-decoder")
    fresh = DeepSDFDecoder(latent_size=config.latent_size)
    info = init_decoder_from(fresh, result.decoder_path)
    assert info["sha256"] == source_manifest["sha256"]
    for key, value in source.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key
    with pytest.raises(CoreppError, match="sizes"):
        init_decoder_from(DeepSDFDecoder(latent_size=config.latent_size + 1), result.decoder_path)

    train, val = shapes
    tuned = dec.train_decoder(train, val, tmp_path / "tuned", config=replace(config, epochs=2),
                              cache_dir=tmp_path / "cache", init_from=result.decoder_path)
    _, manifest = weights.load_model(tuned.decoder_path, expect_architecture="deepsdf-decoder")
    assert manifest["training"]["init_from"]["sha256"] == source_manifest["sha256"]
    assert [h["epoch"] for h in manifest["training"]["history"]] == [0, 1]
    # A trained decoder is a better start than the sphere: the first epoch's loss is lower than from scratch.
    assert tuned.history[0]["loss"] < 0.8 * result.history[0]["loss"]
    # The latents are new (drawn as from scratch), not the source's: the latents file holds this run's.
    fresh_latents = weights.load_tensors(tuned.latents_path)[0]["latents"]
    assert not torch.allclose(fresh_latents, weights.load_tensors(result.latents_path)[0]["latents"])


def test_encoder_init_from_copies_the_features_not_the_head(tiny_assets):
    from corepp.errors import CoreppError
    from corepp.models import build_encoder
    from corepp.train.init_from import HEAD_PREFIX, init_encoder_features_from

    path = tiny_assets.assets / "encoder_corepp"
    source, _ = weights.load_model(path, expect_architecture="corepp-encoder")
    fresh = build_encoder("corepp", source.latent_size)
    head_before = {k: v.clone() for k, v in fresh.state_dict().items() if k.startswith(HEAD_PREFIX)}
    info = init_encoder_features_from(fresh, path, "corepp")
    assert info["tensors"] == len([k for k in source.state_dict() if not k.startswith(HEAD_PREFIX)]) > 0
    for key, value in fresh.state_dict().items():
        if key.startswith(HEAD_PREFIX):
            assert torch.equal(value, head_before[key]), key  # the head starts fresh
        else:
            assert torch.equal(value, source.state_dict()[key]), key
    assert info["head"] == "fresh"
    with pytest.raises(CoreppError):
        init_encoder_features_from(build_encoder("core", source.latent_size), path, "core")  # a CoRe++ file


def test_encoder_init_from_carries_the_head_only_for_the_same_decoder(tiny_assets):
    """A head maps features into one decoder's latent space: it carries over from an encoder trained against
    this run's decoder (its manifest's sha256), and starts fresh for any other."""
    from corepp.models import build_encoder
    from corepp.train.init_from import HEAD_PREFIX, init_encoder_features_from

    path = tiny_assets.assets / "encoder_corepp"
    source, manifest = weights.load_model(path, expect_architecture="corepp-encoder")
    own_decoder = manifest["decoder"]["sha256"]
    assert own_decoder
    for sha, expect in ((own_decoder, "carried"), ("0" * 64, "fresh"), (None, "fresh")):
        fresh = build_encoder("corepp", source.latent_size)
        head_before = {k: v.clone() for k, v in fresh.state_dict().items() if k.startswith(HEAD_PREFIX)}
        info = init_encoder_features_from(fresh, path, "corepp", decoder_sha256=sha)
        assert info["head"] == expect
        for key, value in fresh.state_dict().items():
            if key.startswith(HEAD_PREFIX):
                wanted = source.state_dict()[key] if expect == "carried" else head_before[key]
                assert torch.equal(value, wanted), (sha, key)


def test_train_cli_init_from_reaches_the_stages(tiny_assets, tmp_path, monkeypatch):
    import corepp.cli.train as cli

    seen = _recording_train_encoder(monkeypatch, tmp_path)
    assert cli.train_encoder_main(["--data", str(tiny_assets.root), "--decoder", "d", "--latents", "l", "--out",
                                   str(tmp_path), "--init-from", str(tiny_assets.assets / "encoder_corepp")]) == 0
    assert seen["init_from"] == tiny_assets.assets / "encoder_corepp"


def test_prepared_frames_line_up_with_the_frames_that_preprocess(tiny_assets, tmp_path):
    """A frame that cannot be read is named among the failures and leaves no row; every kept row is that
    frame's own preprocessed tensor (float16) and its copies sit in the same row, so no input is paired with
    another frame's target latent."""
    frames = [f for t in data.open_dataset(tiny_assets.root).tubers(split="val") for f in t.frames][:3]
    broken = tmp_path / "broken_depth.png"
    broken.write_bytes(b"not a png")
    frames.insert(1, replace(frames[0], frame_key="999", depth_path=broken))
    config = PreprocessConfig()
    prepared = prepare_frames(frames, config, copies=2, seed=5)
    assert [f.frame_key for f in prepared.frames] == [frames[i].frame_key for i in (0, 2, 3)]
    assert len(prepared.failures) == 1 and "999" in prepared.failures[0][0]
    assert prepared.tensors.dtype == np.float16 and prepared.tensors.shape == (3, 4, 304, 304)
    assert prepared.copies is not None and prepared.copies.shape == (3, 2, 4, 304, 304)
    for row, frame in enumerate(prepared.frames):
        images = frame.load()
        own = preprocess_frame(images.rgb, images.depth_mm, images.mask, config=config).tensor
        np.testing.assert_array_equal(prepared.tensors[row], own.astype(np.float16))
    again = prepare_frames([frames[i] for i in (0, 2, 3)], config, copies=2, seed=5)
    np.testing.assert_array_equal(again.tensors, prepared.tensors)
    assert prepare_frames(frames[1:2], config, copies=2).copies is None  # nothing kept: no copies either
