"""Calibration: synthetic shape statistics per cultivar within the bounds of the real ones."""

from __future__ import annotations

import pytest

from corepp.synth.report import compare, sample_stats
from corepp.synth.shapes import CULTIVAR_SHAPES


@pytest.fixture(scope="module")
def sample() -> dict:
    # Same sample as the default ``corepp synth --report -`` prints (150 shapes per cultivar, seed 0).
    from corepp.cli.synth import DEFAULT_REPORT_SAMPLE

    return sample_stats(DEFAULT_REPORT_SAMPLE, seed=0, cultivars=("Sayaka", "Kitahime", "Corolle"), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("cultivar", sorted(CULTIVAR_SHAPES))
def test_quantiles_match_real_statistics(sample: dict, cultivar: str) -> None:
    failed = [c for c in compare({cultivar: sample[cultivar]}) if not c.ok]
    assert not failed, "\n".join(f"{c.metric} q{c.level}: {c.synthetic:.3f} vs real {c.real:.3f}" for c in failed)


@pytest.mark.slow
def test_workers_do_not_change_results(tmp_path) -> None:
    from corepp import layout
    from corepp.synth import SynthConfig, synthesize, tuber_id_for

    base = dict(tubers=2, seed=9, frames_per_tuber=(2, 2), neighbours=(1, 2), progress=False)
    synthesize(tmp_path / "one", SynthConfig(**base, workers=1))
    synthesize(tmp_path / "two", SynthConfig(**base, workers=2))
    assert (tmp_path / "one/ground_truth.csv").read_bytes() == (tmp_path / "two/ground_truth.csv").read_bytes()
    tid = tuber_id_for(9, 1)
    a = sorted(p.name for p in layout.image_dir(tmp_path / "one", tid).iterdir())
    b = sorted(p.name for p in layout.image_dir(tmp_path / "two", tid).iterdir())
    assert a == b and a
    for name in a:
        assert (layout.image_dir(tmp_path / "one", tid) / name).read_bytes() == (
            layout.image_dir(tmp_path / "two", tid) / name
        ).read_bytes()


def test_report_dash_prints_a_fresh_sample_by_default(monkeypatch, capsys) -> None:
    """``corepp synth --report -`` alone must compare a fresh sample, not print nothing and succeed."""
    from corepp.cli import synth as cli

    monkeypatch.setattr(cli, "DEFAULT_REPORT_SAMPLE", 2)
    code = cli.main(["--report", "-", "--quiet", "--cultivars", "Kitahime"])
    out = capsys.readouterr().out
    assert "fresh sample, 2 shapes per cultivar (seed 0)" in out
    assert "Kitahime" in out and "volume_ml" in out
    assert code in (0, 1)  # two shapes cannot match quartiles; the exit code reports it either way
