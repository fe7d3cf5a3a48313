"""corepp.resume: one resume policy for ``corepp evaluate`` and ``corepp predict`` (README, "Output folders").

A setting that changes a result refuses a rerun (one line naming it, unless --restart); a setting that only
says how the run is scheduled (batch, workers, threads, engine) may differ and the stored results are reused.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from corepp import complete
from corepp.complete import CompleterConfig
from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.predict import PredictConfig, predict
from corepp.resume import config_differences, read_settings, weights_differences


def _baseline(tiny) -> dict:
    return {"linear": {"baseline_path": tiny.assets / "baseline.json"}}


@pytest.fixture()
def completed(monkeypatch) -> dict[str, int]:
    """How many frames the completers were given (a resumed run gives them none)."""
    calls = {"frames": 0}
    real = complete.Completer.complete_prepared

    def counting(self, prepared, **kwargs):
        calls["frames"] += len(prepared)
        return real(self, prepared, **kwargs)

    monkeypatch.setattr(complete.Completer, "complete_prepared", counting)
    return calls


def _run(command: str, tiny, out: Path, config) -> None:
    if command == "evaluate":
        evaluate(open_dataset(tiny.root).tubers(split="test"), out, config=config, model_paths=_baseline(tiny),
                 progress=False)
    else:
        predict([tiny.root], out, config=config, model_paths=_baseline(tiny), progress=False)


# The same policy, said in each command's config: (first run, a rerun scheduled otherwise, a changed result).
CASES = {
    "evaluate": (EvaluateConfig(methods=("linear",), chamfer_points=500, batch=4),
                 EvaluateConfig(methods=("linear",), chamfer_points=500, batch=1, workers=2),
                 EvaluateConfig(methods=("linear",), chamfer_points=500, batch=4,
                                completion=CompleterConfig(belt_depth_mm=460.0))),
    "predict": (PredictConfig(methods=("linear",), batch_size=4),
                PredictConfig(methods=("linear",), batch_size=1, threads=2, shard_frames=2),
                PredictConfig(methods=("linear",), batch_size=4, completion=CompleterConfig(belt_depth_mm=460.0))),
}


@pytest.mark.parametrize("command", sorted(CASES))
def test_scheduling_may_differ_results_settings_refuse(command, tiny_assets, tmp_path, completed):
    first, scheduled, changed = CASES[command]
    out = tmp_path / "out"
    _run(command, tiny_assets, out, first)
    assert completed["frames"] > 0
    completed["frames"] = 0
    if command == "evaluate":  # a rerun with other batch and workers reuses every row
        _run(command, tiny_assets, out, scheduled)
        assert completed["frames"] == 0
    else:  # another shard size re-plans the shards (recomputed), other batch and threads are no difference
        _run(command, tiny_assets, out, scheduled)
        completed["frames"] = 0
        _run(command, tiny_assets, out, replace(scheduled, batch_size=3, threads=1))
        assert completed["frames"] == 0
    with pytest.raises(CoreppError, match=r"other settings \(completion\.belt_depth_mm=None, now 460\.0\).*--restart"):
        _run(command, tiny_assets, out, changed)
    assert completed["frames"] == 0  # refused before anything was computed


def test_an_evaluation_from_before_the_nesting_resumes_like_for_like(tiny_assets, tmp_path, completed):
    """A config.json with the completion settings at the top (older corepp) is read through the migration:
    the same settings resume, another mesher refuses."""
    out = tmp_path / "out"
    config = EvaluateConfig(methods=("linear",), chamfer_points=500)
    _run("evaluate", tiny_assets, out, config)
    stored = json.loads((out / "config.json").read_text())
    nested = stored.pop("completion")
    flat = {**stored, "meshing": nested["meshing"], "dtype": nested["dtype"], "volume": nested["volume"],
            "belt_depth_mm": nested["belt_depth_mm"], "fit_iterations": nested["cloud_fit"]["max_iterations"],
            "fit_seed": nested["cloud_fit"]["seed"]}
    (out / "config.json").write_text(json.dumps(flat))
    completed["frames"] = 0
    _run("evaluate", tiny_assets, out, config)
    assert completed["frames"] == 0
    (out / "config.json").write_text(json.dumps({**flat, "meshing": "hull"}))
    with pytest.raises(CoreppError, match=r"completion\.meshing='hull', now 'star'"):
        _run("evaluate", tiny_assets, out, config)


def test_stored_settings_are_read_strictly(tmp_path):
    with pytest.raises(CoreppError, match="rows.jsonl holds results but config.json is missing.*--restart"):
        read_settings(tmp_path / "config.json", results="rows.jsonl")
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CoreppError, match="cannot read the stored settings"):
        read_settings(tmp_path / "config.json", results="rows.jsonl")
    with pytest.raises(CoreppError, match="unknown.*'gamma'.*--restart"):
        config_differences({"gamma": 1}, EvaluateConfig(), path=tmp_path / "config.json")
    # Only what the policy allows is left out; a nested setting is named by its dotted place.
    old = EvaluateConfig(batch=2).to_dict()
    assert config_differences(old, EvaluateConfig(batch=9, workers=3), path=tmp_path) == []
    fit = replace(CompleterConfig().cloud_fit, seed=4)
    assert config_differences(old, EvaluateConfig(completion=CompleterConfig(cloud_fit=fit)), path=tmp_path) == [
        "completion.cloud_fit.seed=0, now 4"]
    ids = {"corepp": {"decoder": "a"}, "linear": {"baseline": "b"}}
    assert weights_differences({"corepp": {"decoder": "a"}}, ids, per_method=True) == []  # linear: no rows yet
    assert weights_differences({"corepp": {"decoder": "a"}}, ids) == ["linear weights differ"]
    assert weights_differences({"corepp": {"decoder": "x"}}, ids, per_method=True) == ["corepp weights differ"]
