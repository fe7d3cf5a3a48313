"""The one inference entry point, end to end on a tiny synthetic set with smoke-trained weights."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from corepp.cli import main
from corepp.complete import STAGES, Completer, CompleterConfig
from corepp.data import open_dataset
from corepp.metrics import is_watertight, mesh_volume_ml
from corepp.models import encode
from corepp.records import FrameImages


@pytest.fixture(scope="module")
def frames(tiny_assets):
    return open_dataset(tiny_assets.root).frames(split="test")


@pytest.fixture(scope="module")
def corepp_completer(tiny_assets):
    return Completer(CompleterConfig(method="corepp"), **_paths(tiny_assets, "corepp"))


def _paths(tiny, method):
    a = tiny.assets
    return {
        "decoder_path": a / "decoder",
        "encoder_path": a / f"encoder_{method}",
        "baseline_path": a / "baseline.json",
    }


def test_completion_has_latent_mesh_volume_and_timings(corepp_completer, frames):
    r = corepp_completer.complete(frames[0])
    assert r.name == frames[0].name
    assert r.latent is not None and r.latent.shape == (corepp_completer.decoding.decoder.latent_size,)
    assert set(STAGES) | {"total"} <= set(r.timings_ms)
    assert r.timings_ms["total"] == pytest.approx(sum(r.timings_ms[s] for s in STAGES))
    assert r.timings_ms["encoder"] > 0 and r.timings_ms["preprocess"] > 0
    if r.ok:
        assert is_watertight(r.mesh)
        assert r.volume_ml == pytest.approx(mesh_volume_ml(r.mesh))
        assert r.n_queries > 0
    else:
        assert r.reason  # a failure always says why


def test_inference_is_deterministic_and_batch_matches_single(corepp_completer, frames):
    a = corepp_completer.complete(frames[0])
    b = corepp_completer.complete(frames[0])
    assert np.array_equal(a.latent, b.latent)
    assert a.volume_ml == b.volume_ml
    batch = corepp_completer.complete_batch(frames[:3])
    assert np.allclose(batch[0].latent, a.latent, atol=1e-5)
    assert [r.name for r in batch] == [f.name for f in frames[:3]]


def test_bad_frame_fails_with_reason_and_batch_goes_on(corepp_completer, frames):
    img = frames[0].load()
    empty = FrameImages(rgb=img.rgb, depth_mm=img.depth_mm, mask=np.zeros_like(img.mask))
    results = corepp_completer.complete_batch([(empty, frames[0].intrinsics), frames[1]])
    assert results[0].status == "failed" and "mask" in results[0].reason
    assert results[0].volume_ml is None
    assert results[1].latent is not None


def test_missing_file_is_a_failed_completion_naming_the_file(corepp_completer, frames, tmp_path):
    from dataclasses import replace

    gone = replace(frames[0], rgb_path=tmp_path / "nope_rgb_100.png")
    r = corepp_completer.complete(gone)
    assert r.status == "failed" and "nope_rgb_100.png" in r.reason


def test_linear_baseline_and_paper_meshers(tiny_assets, frames):
    lin = Completer(CompleterConfig(method="linear"), **_paths(tiny_assets, "corepp"))
    r = lin.complete(frames[0])
    assert r.ok and r.volume_ml > 0 and r.mesh is None
    hull = Completer(CompleterConfig(method="corepp").with_paper_meshing(), **_paths(tiny_assets, "corepp"))
    assert hull.decoding.meshing == "hull" and hull.config.dtype == "float32"
    r = hull.complete(frames[0])
    if r.ok:
        assert r.n_queries == 20**3


def test_the_mesher_is_named_by_its_mode_and_built_once_from_the_decoder(tiny_assets):
    """``meshing`` is a mode everywhere and star by default, in the settings and in the mesher; the completer's
    mesher is the decoder's Decoding's, made once from its manifest (clamp included); ``linear`` has none."""
    from corepp.meshing import MeshingConfig

    assert CompleterConfig().meshing == MeshingConfig().mode == "star"
    for mode in ("star", "mcubes"):
        c = Completer(CompleterConfig(method="corepp", meshing=mode), **_paths(tiny_assets, "corepp"))
        assert c.decoding is not None and c.decoding.meshing == mode
        assert c.decoding.mesher == MeshingConfig.for_learned_sdf(mode, clamp_m=c.decoding.clamp_m)
    assert Completer(CompleterConfig(method="linear"), **_paths(tiny_assets, "corepp")).decoding is None


def test_core_uses_its_own_preprocessing(tiny_assets, frames):
    core = Completer(CompleterConfig(method="core"), **_paths(tiny_assets, "core"))
    assert core.preprocess_config.variant == "core"
    assert core.complete(frames[0]).latent is not None


def test_cli_complete_prints_volume_and_writes_mesh(tiny_assets, frames, tmp_path, monkeypatch, capsys):
    from corepp.cli import main

    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    code = main(["complete", str(frames[0].rgb_path), "--out", str(tmp_path), "--method", "linear"])
    out = capsys.readouterr().out
    assert code == 0 and "volume_ml" in out and frames[0].name in out
    code = main(["complete", str(tmp_path / "not_a_frame.png")])
    assert code == 1
    assert "expected a file named" in capsys.readouterr().err


def test_mesh_resolution_sets_the_adaptive_grid_and_keeps_the_clamp_band(tiny_assets):
    """The viewer's and the bench's coarse grid goes through the config, not a patched-in MeshingConfig, so the
    band cap for a clamp-trained decoder stays on."""
    default = Completer(CompleterConfig(method="corepp"), **_paths(tiny_assets, "corepp"))
    coarse = Completer(CompleterConfig(method="corepp", mesh_resolution=(8, 32)), **_paths(tiny_assets, "corepp"))
    d, c = default.decoding.mesher, coarse.decoding.mesher
    assert (d.coarse_resolution, d.target_resolution) == (16, 64)
    assert (c.coarse_resolution, c.target_resolution) == (8, 32)
    assert coarse.decoding.clamp_m is not None
    assert c.max_band_m == d.max_band_m == pytest.approx(0.5 * coarse.decoding.clamp_m)
    assert c.dilate_cells == 1


def test_star_mesh_subdivisions_change_the_drawn_mesh_only(tiny_assets, frames):
    """The viewer's latent shapes are drawn with a quarter of the triangles; their volume is the same Lebedev
    quadrature, so the labels still match the results table."""
    default = Completer(CompleterConfig(method="corepp"), **_paths(tiny_assets, "corepp"))
    light = Completer(CompleterConfig(method="corepp", star_mesh_subdivisions=3), **_paths(tiny_assets, "corepp"))
    assert light.decoding.mesher.star.mesh_subdivisions == 3
    assert light.decoding.mesher.max_band_m == default.decoding.mesher.max_band_m
    assert default.encoder is not None
    prepared = default.prepare(frames[:1])[0].preprocessed
    assert prepared is not None
    tensor = prepared.tensor
    latent = encode(default.encoder, tensor[None].astype(np.float32), batch=1)[0]
    a, b = default.decode(latent), light.decode(latent)
    assert a.status == b.status == "ok" and a.n_queries == b.n_queries
    assert a.mesh is not None and b.mesh is not None and len(a.mesh.vertices) == 2562  # the star mesh, no fallback
    assert len(b.mesh.vertices) == 642 and len(b.mesh.faces) == 1280 and b.mesh.is_watertight
    assert b.volume_ml == pytest.approx(a.volume_ml, rel=1e-6)


def test_star_batch_equals_frame_by_frame_and_mesher_notes_become_warnings(corepp_completer, frames, monkeypatch):
    import corepp.decode as decode

    batch = corepp_completer.complete_batch(frames[:3])  # star: all rays of the 3 frames per decoder call
    for f, b in zip(frames[:3], batch):
        one = corepp_completer.complete(f)
        assert one.status == b.status and one.n_queries == b.n_queries
        if one.ok:
            assert b.volume_ml == pytest.approx(one.volume_ml, rel=1e-5)
    real_one, real_batch = decode.mesh_sdf, decode.mesh_sdf_batch

    def noted(res):
        res.notes.append("12 doubtful rays")
        res.reason = "; ".join(res.notes)
        return res

    monkeypatch.setattr(decode, "mesh_sdf", lambda *a, **k: noted(real_one(*a, **k)))
    monkeypatch.setattr(decode, "mesh_sdf_batch", lambda *a, **k: [noted(r) for r in real_batch(*a, **k)])
    for results in (corepp_completer.complete_batch(frames[:1]), corepp_completer.complete_batch(frames[:2])):
        for r in results:
            if r.ok:
                assert any("doubtful" in w for w in r.warnings) and "doubtful" in r.reason


def test_frames_loaded_ahead_complete_as_frames_do(corepp_completer, frames, tmp_path):
    """A stream decodes frames ahead (load_frame); the completer must treat them exactly like frames,
    including a file that cannot be read, which stays a failed row naming the file."""
    import shutil

    from corepp.complete import load_frame
    from corepp.data import open_dataset

    direct = corepp_completer.complete_batch(frames[:2])
    loaded = [load_frame(f) for f in frames[:2]]
    assert all(x.load_ms > 0 and x.error == "" for x in loaded)
    ahead = corepp_completer.complete_batch(loaded)
    for a, b, x in zip(direct, ahead, loaded):
        assert (a.name, a.status, a.volume_ml) == (b.name, b.status, b.volume_ml)
        assert b.timings_ms["load"] == x.load_ms  # its own decoding time, not the batch's wall share

    root = tmp_path / "data"
    shutil.copytree(frames[0].rgb_path.parents[3], root)
    bad = open_dataset(root).frames(split="test")[0]
    bad.depth_path.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    x = load_frame(bad)
    assert x.images is None and bad.depth_path.name in x.error
    r = corepp_completer.complete_batch([x])[0]
    assert r.status == "failed" and bad.depth_path.name in r.reason


def test_paper_meshing_is_a_transform_and_linear_takes_the_mesh_volume():
    config = CompleterConfig(volume="head", dtype="bfloat16", belt_depth_mm=460.0, build_mesh=False)
    paper = config.with_paper_meshing()
    assert replace(paper, meshing="star") == config  # nothing but the mesher changed
    assert [paper.for_method(m).mesh_mode for m in ("corepp", "core", "deepsdf")] == ["hull", "mcubes", "mcubes"]
    assert paper.for_method("corepp").volume == "head"
    assert paper.for_method("linear").volume == "mesh"  # the regression has no latent for the head


class _Reached(Exception):
    """Raised by the stand-in Completer once every method's settings arrived."""


@pytest.mark.parametrize("command", ["evaluate", "predict"])
def test_meshing_paper_and_volume_head_reach_the_completer(command, tiny_assets, tmp_path, monkeypatch):
    """``--meshing paper`` used to return the paper's config whole, dropping ``--volume head``, ``--dtype`` and
    the belt depth: ``predict --meshing paper --volume head`` then built meshes instead of using the head. The
    settings that reach each method's Completer, from the command line, carry the paper mesher and the rest."""
    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    reached: list[CompleterConfig] = []

    def record(self, config, **paths):
        reached.append(config)
        if len(reached) == 3:
            raise _Reached

    monkeypatch.setattr(Completer, "__init__", record)
    where = ["--data", str(tiny_assets.root), "--split", "test"] if command == "evaluate" else [str(tiny_assets.root)]
    argv = [command, *where, "--out", str(tmp_path / "out"), "--methods", "corepp,core,linear", "--meshing", "paper",
            "--volume", "head", "--dtype", "bfloat16", "--belt-depth-mm", "460", "--fit-iterations", "7"]
    with pytest.raises(_Reached):
        main(argv)
    assert [(c.method, c.mesh_mode, c.volume) for c in reached] == [
        ("corepp", "hull", "head"), ("core", "mcubes", "head"), ("linear", "adaptive", "mesh")]
    for c in reached:
        assert (c.dtype, c.belt_depth_mm, c.cloud_fit.max_iterations) == ("bfloat16", 460.0, 7)
    # Evaluation meshes every frame for Chamfer/F-score; prediction with the head builds no mesh.
    assert {c.meshes for c in reached if c.method != "linear"} == {command == "evaluate"}
