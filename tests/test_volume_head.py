"""The volume head: fitted to a decoder's exact mesher, tied to that decoder, used by the Completer and by the
encoder's volume term."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from corepp.complete import Completer, CompleterConfig
from corepp.data import open_dataset
from corepp.decode import Decoding
from corepp.errors import CoreppError
from corepp.volume_head import VolumeHeadConfig, fit_volume_head, load_volume_head, save_volume_head

SMALL = VolumeHeadConfig(perturbed_per_latent=3, interpolated=30, steps=300, mesh_batch=16)


@pytest.fixture(scope="module")
def fitted(tiny_assets, tmp_path_factory):
    """A head fitted on the tiny decoder's training latents, saved next to copies of the tiny assets."""
    from corepp import weights

    assets = tmp_path_factory.mktemp("head_assets")
    for f in tiny_assets.assets.iterdir():
        shutil.copy(f, assets / f.name)
    decoding = Decoding.load(assets / "decoder", dtype="auto")
    decoder, manifest = decoding.decoder, dict(decoding.manifest)
    tensors, _ = weights.load_tensors(tiny_assets.root.parent / "run" / "decoder" / "train_latents")
    head, head_manifest = fit_volume_head(decoding, tensors["latents"].numpy(), config=SMALL)
    save_volume_head(head, assets / "volume_head", head_manifest)
    return assets, decoder, manifest, head, head_manifest


def _paths(assets):
    return {"decoder_path": assets / "decoder", "encoder_path": assets / "encoder_corepp",
            "volume_head_path": assets / "volume_head"}


def test_manifest_ties_the_head_to_its_decoder_and_records_its_error(fitted):
    _, _, manifest, _, head_manifest = fitted
    assert head_manifest["decoder_sha256"] == manifest["sha256"]
    err = head_manifest["error_vs_mesher"]["holdout"]
    assert err["n"] >= 1 and np.isfinite(err["rmse_ml"])
    lo, hi = head_manifest["volume_range_ml"]
    assert 0 < lo <= hi
    assert head_manifest["targets"]["mesher"]["mode"] == "star"
    with pytest.raises(CoreppError, match="star mesher, got 'hull'"):
        fit_volume_head(Decoding.load(fitted[0] / "decoder", meshing="hull"), np.zeros((3, 8)))


def test_head_tracks_the_mesher_on_latents_it_was_not_fitted_on(fitted):
    from corepp.meshing import MeshingConfig, QueryCube
    from corepp.volume_head import mesher_volumes_ml
    from corepp.weights import decoder_clamp_m

    _, decoder, manifest, head, _ = fitted
    rng = np.random.default_rng(7)
    train = head.z_mean.numpy()[None] + head.z_std.numpy()[None] * rng.normal(0, 0.3, size=(6, head.latent_size))
    clamp_m = decoder_clamp_m(manifest)
    decoding = Decoding(decoder, QueryCube.from_dict(manifest["query_cube"]), clamp_m,
                        MeshingConfig.for_learned_sdf("star", clamp_m=clamp_m), dtype="auto")
    truth = mesher_volumes_ml(decoding, train.astype(np.float32))
    ok = np.isfinite(truth)
    assert ok.sum() >= 3
    pred = head.predict_ml(train[ok])
    # A smoke-trained decoder's shapes vary little, so the head must at least be far closer than their spread.
    assert np.median(np.abs(pred - truth[ok]) / truth[ok]) < 0.10


def test_round_trip_and_decoder_mismatch_is_a_clear_error(fitted, tmp_path):
    assets, _, manifest, head, _ = fitted
    loaded, _ = load_volume_head(assets / "volume_head", decoder_manifest=manifest)
    z = head.z_mean.numpy()[None]
    assert loaded.predict_ml(z) == pytest.approx(head.predict_ml(z), rel=1e-6)
    other = dict(manifest, sha256="0" * 64)
    with pytest.raises(CoreppError, match="fitted to decoder .*fit-volume-head"):
        load_volume_head(assets / "volume_head", decoder_manifest=other)
    with pytest.raises(CoreppError, match="not a volume head"):
        load_volume_head(assets / "decoder")
    (tmp_path / "h").mkdir()
    save_volume_head(head, tmp_path / "h" / "volume_head", {**fitted[4], "decoder_sha256": "0" * 64})
    paths = {**_paths(assets), "volume_head_path": tmp_path / "h" / "volume_head"}
    # a completion can measure its mesh instead, so there the error says so
    with pytest.raises(CoreppError, match="fit-volume-head .*; or use --volume mesh") as err:
        Completer(CompleterConfig(volume="head"), **paths)
    assert "volume_head.json" in str(err.value)


def test_completer_with_the_head_builds_a_mesh_only_when_asked(fitted, tiny_assets):
    assets = fitted[0]
    frames = open_dataset(tiny_assets.root).frames()[:3]
    head = Completer(CompleterConfig(volume="head"), **_paths(assets))
    mesh = Completer(CompleterConfig(volume="mesh"), **_paths(assets))
    fast = head.complete_batch(frames)
    exact = mesh.complete_batch(frames)
    for f, e in zip(fast, exact):
        assert f.ok and f.mesh is None and f.n_queries == 0 and f.volume_mesh_ml is None
        assert f.volume_ml == f.volume_head_ml and f.volume_ml > 0
        assert f.timings_ms["decoder"] == 0.0
        if e.ok:
            assert e.volume_ml == e.volume_mesh_ml and e.volume_head_ml is None
    looked_at = head.complete_batch(frames, mesh=True)  # e.g. the viewer, or --out
    for f, m, e in zip(fast, looked_at, exact):
        assert m.volume_ml == pytest.approx(f.volume_ml)
        if e.ok:
            assert m.mesh is not None and m.volume_mesh_ml == pytest.approx(e.volume_ml, rel=1e-4)


def test_completer_refuses_a_head_of_another_decoder(fitted, tmp_path):
    assets = fitted[0]
    bad = tmp_path / "assets"
    shutil.copytree(assets, bad)
    doc = json.loads((bad / "volume_head.json").read_text())
    doc["decoder_sha256"] = "f" * 64
    (bad / "volume_head.json").write_text(json.dumps(doc))
    with pytest.raises(CoreppError, match="refit"):
        Completer(CompleterConfig(volume="head"), **_paths(bad))
    Completer(CompleterConfig(volume="mesh"), **_paths(bad))  # the mesh path does not need the head


def test_cli_fit_and_complete_with_the_head(fitted, tiny_assets, tmp_path, monkeypatch, capsys):
    from corepp.cli import main

    assets = fitted[0]
    out = tmp_path / "head"
    code = main(
        [
            "fit-volume-head",
            "--decoder",
            str(assets / "decoder"),
            "--latents",
            str(tiny_assets.root.parent / "run" / "decoder" / "train_latents"),
            "--out",
            str(out),
            "--steps",
            "50",
        ]
    )
    assert code == 0 and "held-out" in capsys.readouterr().out
    assert (tmp_path / "head.safetensors").is_file() and (tmp_path / "head.json").is_file()
    monkeypatch.setenv("COREPP_ASSETS", str(assets))
    monkeypatch.chdir(tmp_path)
    frame = open_dataset(tiny_assets.root).frames()[0]
    code = main(["complete", str(frame.rgb_path), "--volume", "head"])
    assert code == 0 and "volume_ml" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.ply"))  # no --out: no mesh written with the head
    code = main(["complete", str(frame.rgb_path), "--volume", "head", "--out", str(tmp_path / "meshes")])
    printed = capsys.readouterr().out
    if code == 0:
        assert list((tmp_path / "meshes").glob("*.ply")) and "mesh" in printed


# ----------------------------------------------------------------------------- the encoder's volume term
def test_volume_loss_scores_the_frames_with_a_true_volume_only(fitted):
    import torch

    from corepp.train.encoder import volume_loss

    head = fitted[3]
    gen = torch.Generator().manual_seed(0)
    z = (head.z_mean + 0.3 * head.z_std * torch.randn(3, head.latent_size, generator=gen)).requires_grad_()
    predicted = head(z).detach()
    true = torch.stack([predicted[0] + 10.0, torch.tensor(float("nan")), predicted[2] - 20.0])
    loss = volume_loss(head, z, true, scale_ml=100.0)
    # The error in ml to first order, V * (log V_pred - log V), over 100 ml, squared and averaged.
    first_order = [float(t * torch.log(p / t)) / 100.0 for t, p in ((true[0], predicted[0]), (true[2], predicted[2]))]
    assert float(loss.detach()) == pytest.approx(np.mean(np.square(first_order)), rel=1e-4)
    assert float(loss.detach()) == pytest.approx((0.1**2 + 0.2**2) / 2, rel=0.3)  # about (error / 100 ml)^2
    loss.backward()
    assert z.grad is not None and float(z.grad[1].abs().sum()) == 0.0  # no truth: no pull on that latent
    assert float(z.grad[0].abs().sum()) > 0 and float(z.grad[2].abs().sum()) > 0
    assert float(volume_loss(head, z, torch.full((3,), float("nan")), scale_ml=100.0)) == 0.0


def test_with_the_other_weights_at_zero_the_volume_term_is_what_trains(fitted, tiny_assets, tmp_path):
    # The latent and contrastive weights at 0: the training loss is the volume term alone. It starts at the tiny
    # encoder's volume error and falls (measured: 106 -> 1.0 over these 4 epochs); with w_volume 0 too nothing is
    # left to train on. The manifest names the head the term went through.
    from corepp import weights
    from corepp.train.config import encoder_preset
    from corepp.train.encoder import train_encoder

    assets = fitted[0]
    ds = open_dataset(tiny_assets.root)
    frames = ds.frames(split="train")
    volumes = {t.tuber_id: t.volume_ml for t in ds.tubers(split="train")}
    run = tiny_assets.root.parent / "run" / "decoder"
    losses = {}
    for w in (0.0, 1.0):
        config = encoder_preset("smoke", epochs=4, lr=3e-4, w_mse=0.0, w_contrastive=0.0, w_volume=w,
                                rotate_deg=0.0, flip=False, brightness=0.0, saturation=0.0, hue=0.0)
        out = train_encoder(frames, [], run / "decoder", run / "train_latents", tmp_path / f"w{w}", config=config,
                            train_volumes_ml=volumes, volume_head_path=assets / "volume_head",
                            init_from=tiny_assets.assets / "encoder_corepp")
        losses[w] = [h["loss"] for h in out.history]
        _, manifest = weights.load_model(out.encoder_path)
        term = manifest["training"]["volume_term"]
        saved_sha = weights.load_tensors(assets / "volume_head")[1]["sha256"]
        assert term == ({"volume_head_sha256": saved_sha, "frames_without_volume": 0} if w else None)
    assert losses[0.0] == [0.0] * 4
    assert losses[1.0][0] > 0 and losses[1.0][-1] < 0.3 * losses[1.0][0], losses[1.0]


def test_the_volume_term_refuses_a_missing_head_and_a_head_of_another_decoder(fitted, tiny_assets, tmp_path):
    from corepp.train.config import encoder_preset
    from corepp.train.encoder import train_encoder

    assets, head, head_manifest = fitted[0], fitted[3], fitted[4]
    ds = open_dataset(tiny_assets.root)
    frames = ds.frames(split="train")
    volumes = {t.tuber_id: t.volume_ml for t in ds.tubers(split="train")}
    run = tiny_assets.root.parent / "run" / "decoder"
    config = encoder_preset("smoke", w_volume=1.0)
    with pytest.raises(CoreppError, match="--w-volume 1 needs a volume head"):
        train_encoder(frames, [], run / "decoder", run / "train_latents", tmp_path / "a", config=config,
                      train_volumes_ml=volumes)
    save_volume_head(head, tmp_path / "other", {**head_manifest, "decoder_sha256": "0" * 64})
    with pytest.raises(CoreppError, match="fitted to decoder 000000000000") as err:
        train_encoder(frames, [], run / "decoder", run / "train_latents", tmp_path / "b", config=config,
                      train_volumes_ml=volumes, volume_head_path=tmp_path / "other")
    assert "other.json" in str(err.value)
    assert "--volume" not in str(err.value)  # train-encoder has no such option: its advice is the refit alone
    with pytest.raises(CoreppError, match="no training tuber has a true volume"):
        train_encoder(frames, [], run / "decoder", run / "train_latents", tmp_path / "c", config=config,
                      train_volumes_ml={k: None for k in volumes}, volume_head_path=assets / "volume_head")
