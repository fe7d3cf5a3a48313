"""``corepp bench --robustness``: how much each method's volume moves when a frame is perturbed.

The same frames are completed once as recorded and once under each perturbation of :mod:`corepp.perturb`
(flank skirt, more holes, mask eroded / dilated, depth noise x2, camera higher / lower, pin hidden, brighter /
darker), by every method, through the one inference path (:meth:`corepp.complete.Completer.complete_batch`).
For each perturbation and method the table gives the median and 90th percentile of ``|ΔV| / V`` (against the
method's own prediction on the unperturbed frame: how far the input change moves the output) and the change
of the volume RMSE against the ground truth on the same frames (whether it moves it the wrong way); a second
table splits the median signed ``ΔV / V`` by season (the year of ``ground_truth.csv``'s ``measurement_day``,
which tells the camera heights apart), since a perturbation may move the volume one way at one height and the
other way at the other.

Why a bench mode and not a script under ``benchmarks/``: it needs nothing beyond the library, reruns with one
command whenever the weights change (the retrained weights are measured with the same table), and its options
and bad-input handling are the CLI's. It measures; it asserts nothing.

A frame a perturbation cannot apply to (no belt in view for the skirt, no pin found) is counted in the
``not_applied`` column with its reason in the per-frame table, never averaged in as "unchanged"; a completion
that fails is counted in ``failed``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from corepp import layout, perturb, resume
from corepp.camera import Intrinsics
from corepp.cli_config import check_ranges, cli
from corepp.complete import Completer, CompleterConfig, LoadedFrame, Method, load_frame
from corepp.errors import CoreppError
from corepp.evaluate import weights_identity
from corepp.records import Frame, FrameImages, Tuber
from corepp.synth.noise import DepthNoise
from corepp.synth.pin import PIN_RGB

__all__ = ["RobustnessConfig", "Perturbation", "perturbations", "TuberNotes", "tuber_notes", "run_robustness",
           "summarise", "markdown_table", "season_table", "OUTPUT_FILES", "run_settings", "check_rerun",
           "write_outputs"]

BASELINE = "none"


@dataclass(frozen=True)
class RobustnessConfig:
    """What the perturbation benchmark runs (``corepp bench --robustness``).

    Attributes:
        methods: Methods to run (``deepsdf`` is allowed, and slow: ~30 s per frame per perturbation).
        seed: Seed of the random perturbations (holes, noise); frame ``i`` of perturbation ``j`` draws from
            ``default_rng([seed, j, i])``, so a rerun gives the same pixels whatever the batch size.
        batch: Frames per :meth:`Completer.complete_batch` call.
        skirt_band_px: Width of the flank skirt (pixels from the mask's edge).
        skirt_floor_above_belt_mm: Where the skirt's outer edge ends above the belt.
        holes_share: Share of the tuber's pixels with depth that lose it.
        mask_px: Erosion and dilation of the mask (pixels).
        noise_factor: Multiplier of the depth noise's standard deviation.
        camera_shift_mm: Camera moved this much higher and lower.
        brightness_change: RGB scaled by ``1 ± this``.
        progress: Show a progress bar.
    """

    methods: tuple[Method, ...] = field(default=("corepp", "core", "linear"), metadata=cli(
        "methods to run, comma-separated (deepsdf: slow)", sep=","))
    seed: int = field(default=0, metadata=cli("seed of the random perturbations"))
    batch: int = field(default=8, metadata=cli("frames per completion batch", min=1))
    skirt_band_px: float = field(default=10.0, metadata=cli("flank skirt: width in pixels", min=1.0))
    skirt_floor_above_belt_mm: float = field(default=5.0, metadata=cli(
        "flank skirt: its outer edge ends this far above the belt", min=0.0))
    holes_share: float = field(default=0.15, metadata=cli("more holes: share of the tuber's depth pixels lost",
                                                          min=0.0))
    mask_px: int = field(default=3, metadata=cli("mask erosion and dilation in pixels", min=1))
    noise_factor: float = field(default=2.0, metadata=cli("depth noise: multiplier of its standard deviation",
                                                          min=1.0))
    camera_shift_mm: float = field(default=10.0, metadata=cli("camera moved this much higher and lower",
                                                              min=0.0))
    brightness_change: float = field(default=0.2, metadata=cli("RGB scaled by 1 +- this", min=0.0))
    progress: bool = field(default=True, metadata=cli("progress bar", negative_flag="--quiet"))

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.methods:
            raise CoreppError("--methods: give at least one method")
        if self.holes_share >= 1.0:
            raise CoreppError(f"--holes-share must be below 1, got {self.holes_share}")
        if self.brightness_change >= 1.0:
            raise CoreppError(f"--brightness-change must be below 1, got {self.brightness_change}")


@dataclass(frozen=True)
class FrameContext:
    """What a perturbation may use beside the pixels: the camera and the tuber's pin colour (None: unknown)."""

    intrinsics: Intrinsics
    pin_color: str | None


@dataclass(frozen=True)
class Perturbation:
    """One column of the benchmark: a name, what it does, and the function (raises CoreppError: not applied)."""

    name: str
    what: str
    apply: Callable[[FrameImages, FrameContext, np.random.Generator], FrameImages]


def _hide_pin(images: FrameImages, ctx: FrameContext, rng: np.random.Generator) -> FrameImages:
    if ctx.pin_color is None or ctx.pin_color not in PIN_RGB:
        raise CoreppError(f"pin colour {ctx.pin_color!r} is not a known pin colour: pin position unknown")
    pin_px = perturb.find_pin(images, PIN_RGB[ctx.pin_color])
    if not pin_px.any():
        raise CoreppError(f"no {ctx.pin_color} pin visible inside the mask")
    return perturb.hide_pin(images, pin_px)


def perturbations(config: RobustnessConfig = RobustnessConfig()) -> tuple[Perturbation, ...]:
    """The perturbations of one run, with ``config``'s strengths (in the order of the table)."""
    c = config
    sd = DepthNoise().sd_mm_at_300  # the generator's D405 model: 0.45 mm at 300 mm
    up, px, b = c.camera_shift_mm, c.mask_px, c.brightness_change
    return (
        Perturbation("flank-skirt", f"edge depth sloping to {c.skirt_floor_above_belt_mm:g} mm above the belt over "
                     f"{c.skirt_band_px:g} px",
                     lambda im, ctx, rng: perturb.flank_skirt(im, band_px=c.skirt_band_px,
                                                              floor_above_belt_mm=c.skirt_floor_above_belt_mm)),
        Perturbation("more-holes", f"{100 * c.holes_share:g} % of the tuber's depth pixels lost in patches",
                     lambda im, ctx, rng: perturb.more_holes(im, rng, share=c.holes_share)),
        Perturbation(f"mask-eroded-{px}px", f"mask eroded by {px} px",
                     lambda im, ctx, rng: perturb.erode_mask(im, px=px)),
        Perturbation(f"mask-dilated-{px}px", f"mask dilated by {px} px",
                     lambda im, ctx, rng: perturb.dilate_mask(im, px=px)),
        Perturbation(f"depth-noise-x{c.noise_factor:g}", f"depth noise sd x{c.noise_factor:g} ({sd:g} mm at 300 mm)",
                     lambda im, ctx, rng: perturb.depth_noise(im, rng, sd_mm_at_300=sd, factor=c.noise_factor)),
        Perturbation(f"camera-higher-{up:g}mm", f"camera {up:g} mm higher (depth +{up:g} mm, image scaled)",
                     lambda im, ctx, rng: perturb.camera_height(im, ctx.intrinsics, shift_mm=up)),
        Perturbation(f"camera-lower-{up:g}mm", f"camera {up:g} mm lower (depth -{up:g} mm, image scaled)",
                     lambda im, ctx, rng: perturb.camera_height(im, ctx.intrinsics, shift_mm=-up)),
        Perturbation("pin-hidden", "the pin's colour blob in-painted (pin colour from ground_truth.csv)", _hide_pin),
        Perturbation(f"brighter-{100 * b:g}pct", f"RGB x{1 + b:g}",
                     lambda im, ctx, rng: perturb.brightness(im, factor=1 + b)),
        Perturbation(f"darker-{100 * b:g}pct", f"RGB x{1 - b:g}",
                     lambda im, ctx, rng: perturb.brightness(im, factor=1 - b)),
    )


@dataclass(frozen=True)
class TuberNotes:
    """What ``ground_truth.csv`` says of a tuber beyond the records: its pin's colour and its season (the year of
    ``measurement_day``, which tells the camera height apart: 2023 ≈ 330 mm, 2025 higher); "" = not given."""

    pin_color: str = ""
    season: str = ""


def tuber_notes(root: Path) -> dict[str, TuberNotes]:
    """``tuber id -> TuberNotes`` from the dataset's ``ground_truth.csv`` (empty without one)."""
    path = Path(root) / layout.GROUND_TRUTH_CSV
    if not path.is_file():
        return {}
    with path.open(newline="") as fh:
        return {row["label"]: TuberNotes((row.get("pin_color") or "").strip().lower(),
                                         (row.get("measurement_day") or "").strip()[:4])
                for row in csv.DictReader(fh) if row.get("label")}


def run_robustness(frames: Sequence[Frame], tubers: Sequence[Tuber], *, config: RobustnessConfig = RobustnessConfig(),
                   completer_config: CompleterConfig | None = None, notes: dict[str, TuberNotes] | None = None,
                   model_paths: dict[str, dict] | None = None) -> pd.DataFrame:
    """One row per frame, perturbation (``none`` = as recorded) and method: season, volume, status, reason.

    Args:
        frames: The frames (read once; each perturbation starts from the recorded pixels).
        tubers: Their tubers (ground-truth volumes).
        config: Methods and perturbation strengths.
        completer_config: Mesher, precision, volume source of every method (its ``method`` is replaced);
            None = :class:`CompleterConfig`'s defaults.
        notes: ``tuber id -> TuberNotes`` (:func:`tuber_notes`): the pin colour (a tuber without one gets "not
            applied" for the pin) and the season.
        model_paths: Per method, the :class:`Completer` weight paths (default: the shipped weights).
    """
    truth = {t.tuber_id: t.volume_ml for t in tubers}
    notes = notes or {}
    paths = model_paths or {}
    base = completer_config or CompleterConfig()
    completers = {m: Completer(replace(base, method=m), **paths.get(m, {})) for m in config.methods}
    loaded = [load_frame(f) for f in frames]
    columns: list[tuple[str, Perturbation | None]] = [(BASELINE, None)] + [(p.name, p) for p in perturbations(config)]
    rows: list[dict] = []
    bar = tqdm(total=len(columns) * len(frames) * len(completers), desc="robustness", unit="completion",
               disable=not config.progress)
    for j, (name, p) in enumerate(columns):
        items: list[LoadedFrame | None] = []  # None: not applied (reason in `reasons`)
        reasons: list[str] = []
        for i, (frame, lf) in enumerate(zip(frames, loaded)):
            reason = ""
            item: LoadedFrame | None = lf  # an unreadable frame goes on: the completer records its failure
            if p is not None and lf.images is not None:
                ctx = FrameContext(frame.intrinsics, notes.get(frame.tuber_id, TuberNotes()).pin_color or None)
                try:
                    images = p.apply(lf.images, ctx, np.random.default_rng([config.seed, j, i]))
                    item = LoadedFrame(lf.name, images, lf.intrinsics)
                except CoreppError as err:
                    item, reason = None, f"not applied: {err}"
            items.append(item)
            reasons.append(reason)
        for method, completer in completers.items():
            todo = [i for i, item in enumerate(items) if item is not None]
            results: dict[int, tuple[str, float | None, str]] = {}
            for k in range(0, len(todo), config.batch):
                chunk = todo[k : k + config.batch]
                done = completer.complete_batch([items[i] for i in chunk])  # type: ignore[misc]
                for i, r in zip(chunk, done):
                    results[i] = (r.status, r.volume_ml if r.ok else None, r.reason)
                bar.update(len(chunk))
            bar.update(len(items) - len(todo))
            for i, frame in enumerate(frames):
                status, volume, why = results.get(i, ("not applied", None, reasons[i]))
                rows.append({"frame": frame.name, "tuber": frame.tuber_id,
                             "season": notes.get(frame.tuber_id, TuberNotes()).season, "perturbation": name,
                             "method": method, "status": status, "volume_ml": volume,
                             "true_volume_ml": truth.get(frame.tuber_id), "reason": why})
    bar.close()
    return pd.DataFrame(rows)


def summarise(per_frame: pd.DataFrame, *, by_season: bool = False) -> pd.DataFrame:
    """Per perturbation and method (and season, with ``by_season``): frames, not applied, failed, and over the
    frames where the recorded and the perturbed frame both completed: median and p90 of ``|ΔV| / V`` in %, the
    median signed ``ΔV / V``, the volume RMSE of the recorded and of the perturbed frames against the ground
    truth, and its change."""
    base = per_frame[per_frame["perturbation"] == BASELINE].set_index(["method", "frame"])
    keys = ["perturbation", "method"] + (["season"] if by_season else [])
    out = []
    for key, g in per_frame[per_frame["perturbation"] != BASELINE].groupby(keys, sort=False, dropna=False):
        name, method = key[0], key[1]
        g = g.set_index(["method", "frame"])
        b = base.loc[g.index]
        applied = g["status"] != "not applied"
        both = applied & (g["status"] == "ok") & (b["status"] == "ok")
        v0 = b.loc[both, "volume_ml"].astype(float)
        v1 = g.loc[both, "volume_ml"].astype(float)
        rel = 100.0 * (v1 - v0) / v0
        truth = g.loc[both, "true_volume_ml"].astype(float)
        known = truth.notna()
        rmse0 = float(np.sqrt(np.mean((v0[known] - truth[known]) ** 2))) if known.any() else float("nan")
        rmse1 = float(np.sqrt(np.mean((v1[known] - truth[known]) ** 2))) if known.any() else float("nan")
        out.append({
            "perturbation": name, "method": method, **({"season": key[2]} if by_season else {}),
            "frames": len(g), "not_applied": int((~applied).sum()),
            "failed": int((applied & ~both).sum()), "compared": int(both.sum()),
            "median_abs_dv_pct": float(rel.abs().median()) if len(rel) else float("nan"),
            "p90_abs_dv_pct": float(rel.abs().quantile(0.9)) if len(rel) else float("nan"),
            "median_dv_pct": float(rel.median()) if len(rel) else float("nan"),
            "rmse_recorded_ml": rmse0, "rmse_perturbed_ml": rmse1, "rmse_change_ml": rmse1 - rmse0,
        })
    return pd.DataFrame(out)


def markdown_table(summary: pd.DataFrame, methods: Sequence[str]) -> str:
    """One row per perturbation, one ``median / p90 |ΔV|/V %, RMSE change ml`` cell per method."""
    head = "| perturbation | frames | " + " | ".join(f"{m}: median / p90 \\|ΔV\\|/V %, ΔRMSE ml" for m in methods)
    lines = [head + " |", "|---|---|" + "---|" * len(methods)]
    for name, g in summary.groupby("perturbation", sort=False):
        g = g.set_index("method")
        first = g.iloc[0]
        n = f"{int(first['compared'])}"
        if int(first["not_applied"]):
            n += f" ({int(first['not_applied'])} n/a)"
        cells = []
        for m in methods:
            if m not in g.index:
                cells.append("–")
                continue
            r = g.loc[m]
            fail = f", {int(r['failed'])} failed" if int(r["failed"]) else ""
            cells.append(f"{r['median_abs_dv_pct']:.1f} / {r['p90_abs_dv_pct']:.1f}, "
                         f"{r['rmse_change_ml']:+.1f}{fail}")
        lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def season_table(by_season: pd.DataFrame, methods: Sequence[str]) -> str:
    """One row per perturbation, per method and season the median signed ``ΔV / V`` (%): which way it moves."""
    seasons = sorted(by_season["season"].unique())
    cols = [(m, se) for m in methods for se in seasons]
    lines = ["| perturbation | " + " | ".join(f"{m} {se or '?'}: median ΔV/V %" for m, se in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for name, g in by_season.groupby("perturbation", sort=False):
        g = g.set_index(["method", "season"])
        cells = [f"{g.loc[c, 'median_dv_pct']:+.1f}" if c in g.index else "–" for c in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: What a robustness run writes in its ``--out`` (``--restart`` removes these, and nothing else).
OUTPUT_FILES = ("robustness_frames.csv", "robustness.csv", "robustness_by_season.csv", "robustness.md",
                "robustness.json")
#: Settings that only schedule a run: a rerun may change them and still replace the tables.
SCHEDULE_SETTINGS = ("threads",)


def run_settings(config: RobustnessConfig, completer_config: CompleterConfig, *, data: Path,
                 model_paths: dict[str, dict] | None = None, extra: dict | None = None) -> dict:
    """What made a robustness table (``robustness.json``): data, perturbations, completion settings, the
    weights' sha256 and ``extra`` (frames, split, threads), as plain JSON values."""
    completer = {k: v for k, v in asdict(completer_config).items() if k != "method"}  # one per method
    settings = {"data": str(data), "robustness": asdict(config), "completer": completer,
                "weights": weights_identity(config.methods, model_paths or {}), **(extra or {})}
    return dict(json.loads(json.dumps(settings, default=str)))


def check_rerun(out: Path, settings: dict) -> None:
    """Refuse, before anything runs, to replace tables in ``out`` that other settings or weights made: their
    numbers would be lost without a word (the same tables from the same settings are simply made again).

    Raises:
        CoreppError: One line naming each difference (:mod:`corepp.resume`), or that the stored settings are
            missing or unreadable.
    """
    if not any((out / name).exists() for name in OUTPUT_FILES):
        return
    path = out / "robustness.json"
    stored = dict(resume.read_settings(path, results="robustness.csv"))
    now = dict(settings)
    stored_weights, now_weights = stored.pop("weights", None), now.pop("weights", {})
    resume.refuse(path, [*resume.settings_differences(stored, now, may_differ=SCHEDULE_SETTINGS),
                         *resume.weights_differences(stored_weights, now_weights)])


def write_outputs(out: Path, per_frame: pd.DataFrame, summary: pd.DataFrame, *, config: RobustnessConfig,
                  data: Path, settings: dict) -> None:
    """``robustness_frames.csv``, ``robustness.csv``, ``robustness_by_season.csv``, ``robustness.md`` (both
    tables) and ``settings`` (:func:`run_settings`, with the weights' sha256) as ``robustness.json`` in
    ``out``; each file is written whole, then moved into place."""
    out.mkdir(parents=True, exist_ok=True)
    base = per_frame[per_frame["perturbation"] == BASELINE]
    recorded = {m: _rmse(g) for m, g in base.groupby("method", sort=False)}
    md = [f"Perturbation benchmark on {data} ({base['frame'].nunique()} frames): median / p90 of |ΔV|/V (%, "
          "against each method's prediction on the recorded frame) and the change of the volume RMSE against "
          "the ground truth (ml) on the same frames.", "",
          markdown_table(summary, config.methods), "",
          "Recorded-frame RMSE (ml): " + ", ".join(f"{m} {v:.1f}" for m, v in recorded.items()), ""]
    md += [f"- {p.name}: {p.what}" for p in perturbations(config)]
    by_season = summarise(per_frame, by_season=True)
    md += ["", "Median signed ΔV/V by season (the year of measurement_day; '?' = not given):", "",
           season_table(by_season, config.methods)]
    for name, text in (("robustness_frames.csv", per_frame.to_csv(index=False)),
                       ("robustness.csv", summary.to_csv(index=False)),
                       ("robustness_by_season.csv", by_season.to_csv(index=False)),
                       ("robustness.md", "\n".join(md) + "\n"),
                       ("robustness.json", json.dumps(settings, indent=2) + "\n")):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)


def _rmse(g: pd.DataFrame) -> float:
    ok = (g["status"] == "ok") & g["true_volume_ml"].notna()
    e = g.loc[ok, "volume_ml"].astype(float) - g.loc[ok, "true_volume_ml"].astype(float)
    return float(np.sqrt(np.mean(e**2))) if ok.any() else float("nan")
