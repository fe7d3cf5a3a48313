"""corepp.config_io: the one strict reader of stored configs, and its explicit migrations."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import pytest

from corepp.config_io import Added, DictConfig, Migration, from_dict, to_dict
from corepp.errors import CoreppError
from corepp.meshing import MeshingConfig, QueryCube
from corepp.preprocess import PreprocessConfig
from corepp.train.config import DECODER_PRESETS, ENCODER_PRESETS, DecoderTrainConfig, EncoderTrainConfig


@dataclass(frozen=True)
class Inner(DictConfig):
    size: int = 3
    mode: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Outer(DictConfig):
    name: str  # no default: must be stored
    pair: tuple[float, float] = (0.5, 2.0)
    inner: Inner = field(default_factory=Inner)
    where: Path | None = None

    MIGRATIONS: ClassVar[tuple[Migration, ...]] = (Added("where", "/old", why="files before 'where' used /old"),)


def test_round_trip_through_json_with_nested_configs_tuples_and_paths():
    config = Outer(name="x", pair=(1.0, 3.0), inner=Inner(size=7, mode="b"), where=Path("/data"))
    doc = json.loads(json.dumps(config.to_dict()))
    assert doc == {"name": "x", "pair": [1.0, 3.0], "inner": {"size": 7, "mode": "b"}, "where": "/data"}
    assert Outer.from_dict(doc) == config


@pytest.mark.parametrize(("doc", "problem"), [
    ({"name": "x", "colour": 1}, "unknown Outer setting 'colour'"),
    ({"name": "x", "inner": {"size": 1, "depth": 2}}, "unknown Inner setting 'inner.depth'"),
    ({"pair": [1, 2]}, "'name' is missing (it has no default)"),
    ({"name": "x", "pair": [1, 2, 3]}, "pair: expected 2 values, got 3"),
    ({"name": "x", "inner": {"size": "7"}}, "inner.size: expected an integer, got '7'"),
    ({"name": "x", "inner": {"mode": "c"}}, "inner.mode: 'c' is not one of 'a', 'b'"),
    ({"name": "x", "inner": [1]}, "inner: expected a JSON object"),
])
def test_bad_documents_are_one_error_naming_the_key_and_the_file(doc, problem):
    with pytest.raises(CoreppError) as info:
        Outer.from_dict(doc, path="run/manifest.json")
    assert str(info.value).startswith("run/manifest.json: ")
    assert problem in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_keys_take_the_default_and_migrations_the_old_value():
    read = Outer.from_dict({"name": "x", "inner": {}})
    assert read.pair == (0.5, 2.0) and read.inner == Inner()
    assert read.where == Path("/old")  # the migration, not the field's default (None)
    assert from_dict(Outer, {"name": "x"}, migrations=()).where is None


def test_a_refused_value_names_the_file():
    with pytest.raises(CoreppError, match=r"^enc\.json: bad crop settings"):
        PreprocessConfig.from_dict({**PreprocessConfig().to_dict(), "size_px": 2}, path="enc.json")


def test_old_encoder_manifests_keep_the_paper_pixels():
    """Encoders trained before metric resampling: their manifests lack reference_depth_mm and saw raw pixels."""
    old = {k: v for k, v in PreprocessConfig().to_dict().items() if k != "reference_depth_mm"}
    assert PreprocessConfig.from_dict(old).reference_depth_mm is None
    assert PreprocessConfig.from_dict(PreprocessConfig().to_dict()).reference_depth_mm == 300.0


def test_shipped_manifests_read_strictly():
    from corepp.weights import default_paths, read_manifest

    paths = default_paths()
    decoder = read_manifest(paths["decoder"])
    assert QueryCube.from_dict(decoder["query_cube"]).half_extent_m > 0
    assert DecoderTrainConfig.from_dict(decoder["training"]["schedule"]).epochs >= 1
    for arch in ("corepp", "core"):
        encoder = read_manifest(paths[f"encoder_{arch}"])
        pre = PreprocessConfig.from_dict(encoder["preprocess"])
        assert pre.variant == arch
        # a manifest older than metric resampling (the shipped CoRe encoder's) reads as the paper's pixels
        assert pre.reference_depth_mm == encoder["preprocess"].get("reference_depth_mm")
        assert EncoderTrainConfig.from_dict(encoder["training"]["schedule"]).arch == arch


@pytest.mark.parametrize("config", [MeshingConfig(), QueryCube(), *DECODER_PRESETS.values(), *ENCODER_PRESETS.values()])
def test_library_configs_round_trip(config):
    assert type(config).from_dict(json.loads(json.dumps(to_dict(config)))) == config
