"""The viewer's charts and tables: the per-band bar chart (plotly) and markdown tables.

Each takes one of :meth:`corepp_viewer.results.ResultsTable.summary`'s long summaries (one row per group and
method), so a chart shows exactly the numbers of the rows it was made from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import pandas as pd
import plotly.graph_objects as go

from corepp_viewer.results import METHOD_TITLES

_COLORS = {"corepp": "#1f77b4", "core": "#ff7f0e", "linear": "#7f7f7f"}
VALUE_TITLES = {"rmse_ml": "Volume RMSE per image band (ml)", "median_volume_ml": "Median predicted volume per "
                "image band (ml)"}
GT_METRICS = ("true", "error_ml", "chamfer_mm", "precision", "recall", "fscore")


def _fmt(v: Any, digits: int = 1) -> str:
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


def markdown_table(df: pd.DataFrame, columns: Sequence[tuple[str, str]], *, digits: int = 1) -> str:
    """``df`` as a markdown table with ``(column, header)`` pairs (missing columns are skipped)."""
    cols = [(c, h) for c, h in columns if c in df]
    lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(row[c], digits) for c, _ in cols) + " |")
    return "\n".join(lines)


def _of(summary: pd.DataFrame, method: str) -> pd.DataFrame:
    return summary[summary["method"] == method]


def best_band(bands: pd.DataFrame, method: str = "corepp") -> str | None:
    """The band with the lowest RMSE of ``method`` (None when no band has one)."""
    part = _of(bands, method)
    if "rmse_ml" not in part or not part["rmse_ml"].notna().any():
        return None
    return str(part.loc[part["rmse_ml"].idxmin(), "band"])


def evaluated_counts(summary: pd.DataFrame, key: str) -> pd.DataFrame:
    """Per group of ``key`` (in order): ``done``, its frames with a row of any method so far, and ``total``,
    all its frames. The chart and the tables of the Regions tab both count with this, so on partial results
    they agree (the RMSE beside a count comes from the ``done`` frames)."""
    per = summary.groupby(key, sort=False).agg(done=("n", "max"), total=("n_frames", "first"))
    return per.astype(int)


def _done_word(value: str) -> str:
    """How the counted frames are named: evaluated (an error needs ground truth) or predicted."""
    return "evaluated" if value == "rmse_ml" else "predicted"


def count_text(done: int, total: int) -> str:
    """"done/total" frames of a group ("0" for a group without frames)."""
    return f"{done}/{total}" if total else "0"


def band_counts(bands: pd.DataFrame) -> list[str]:
    """Per band (in order) "evaluated/all": frames with a row of any method so far, of the band's frames."""
    return [count_text(r.done, r.total) for r in evaluated_counts(bands, "band").itertuples()]


def band_figure(bands: pd.DataFrame, methods: Sequence[str], *, value: str = "rmse_ml") -> go.Figure:
    """Grouped bars of ``value`` per image band, "evaluated/all" frame counts above, the best CoRe++ band
    marked (for the RMSE)."""
    fig = go.Figure()
    x = list(dict.fromkeys(bands["band"]))
    for m in methods:
        part = _of(bands, m)
        if part.empty:
            continue
        counts = [f"n={int(n)}" if n else "" for n in part["n"]]
        fig.add_bar(name=METHOD_TITLES.get(m, m), x=list(part["band"]), y=list(part[value]),
                    marker_color=_COLORS.get(m), hovertext=counts,
                    hovertemplate="%{x}: %{y:.1f} ml (%{hovertext})<extra></extra>")
    # The counts sit in a row above the plot (not on the bars, which they would hide); the invisible trace
    # carries them for tests and hover.
    counts = band_counts(bands)
    fig.add_scatter(name="frames", x=x, y=[0] * len(x), mode="markers", marker=dict(opacity=0), text=counts,
                    showlegend=False, hovertemplate="%{x}: %{text} frames<extra></extra>")
    for band, text in zip(x, counts):  # upright they ran together ("12/1212/12") in a narrow panel
        fig.add_annotation(x=band, y=1.0, yref="paper", yanchor="bottom", text=text, showarrow=False,
                           textangle=-90, font=dict(size=10, color="#444"))
    best = best_band(bands) if value == "rmse_ml" else None
    if best is not None:
        part = _of(bands, "corepp")
        y = float(part.loc[part["band"] == best, "rmse_ml"].iloc[0])
        fig.layout.annotations = (dict(x=best, y=y, text="best", showarrow=True, arrowhead=2, ay=-30),
                                  *fig.layout.annotations)
    title = VALUE_TITLES.get(value, value)
    # viser sizes the figure (height = width x the panel's aspect); the title sits a little below the top edge,
    # which the panel's frame would otherwise cut.
    fig.update_layout(barmode="group", height=440, margin=dict(l=40, r=10, t=115, b=120),
                      title=dict(text=f"{title}<br><sup>above the bars: frames {_done_word(value)} / frames in the "
                                      "band</sup>",
                                 font=dict(size=12), x=0.02, xanchor="left", y=0.955, yanchor="top"),
                      xaxis=dict(title="vertical position (px)", tickangle=-45), yaxis=dict(title="ml"),
                      legend=dict(orientation="h", y=-0.42, x=0))
    return fig


def group_markdown(summary: pd.DataFrame, key: str, methods: Sequence[str], *, value: str = "rmse_ml") -> str:
    """A long summary (size classes or cultivars) as markdown: one row per group, its frames evaluated / all
    (as the band chart counts, :func:`evaluated_counts`) and ``value`` per method (over the evaluated frames)."""
    wide = summary.pivot_table(index=key, columns="method", values=value, aggfunc="first", dropna=False, sort=False)
    counts = evaluated_counts(summary, key)
    # A non-breaking hyphen keeps "100-150" on one line in a narrow panel.
    table = pd.DataFrame({"group": [str(g).replace("-", "\u2011") for g in counts.index],
                          "frames": [count_text(r.done, r.total) for r in counts.itertuples()]})
    what = "RMSE ml" if value == "rmse_ml" else "median ml"
    cols = [("group", "group"), ("frames", f"frames {_done_word(value)}/all")]
    for m in methods:
        if m in wide:
            table[m] = wide[m].reindex(counts.index).to_numpy()
            cols.append((m, f"{METHOD_TITLES.get(m, m)} {what}"))
    return markdown_table(table, cols)


STAGE_ROWS = (("load_ms", "load ms"), ("preprocess_ms", "preprocess ms"), ("encoder_ms", "encoder ms"),
              ("decoder_ms", "decoder ms"), ("meshing_ms", "meshing ms"), ("volume_ms", "volume ms"))


def metrics_markdown(rows: dict[str, dict[str, Any]], true_volume_ml: float | None, *,
                     ground_truth: bool = True) -> str:
    """The selected frame's readout: one column per method, one row per metric (no ground-truth rows
    without ground truth).

    Every stage of ``total ms`` has a row (loading, reading and decoding the files, included), so the stages add
    up to the total; a stage a method does not have (the linear regression has no encoder, decoder or mesher:
    its time is 0) reads "–", not "0.0".
    """
    methods = list(rows)
    header = "| | " + " | ".join(METHOD_TITLES.get(m, m) for m in methods) + " |"
    lines = [header, "|---|" + "---|" * len(methods)]
    spec = [("status", "status", 0), ("volume_ml", "volume ml", 1), ("true", "true ml", 1), ("error_ml", "error ml", 1),
            ("chamfer_mm", "Chamfer mm", 2), ("precision", "precision %", 1), ("recall", "recall %", 1),
            ("fscore", "F-score %", 1), *((k, t, 1) for k, t in STAGE_ROWS), ("total_ms", "total ms", 1),
            ("source", "source", 0)]
    stages = {k for k, _ in STAGE_ROWS}
    for key, title, digits in spec:
        if not ground_truth and key in GT_METRICS:
            continue
        cells = []
        for m in methods:
            v = true_volume_ml if key == "true" else rows[m].get(key, math.nan)
            if key in stages and isinstance(v, (int, float)) and v == 0:
                v = math.nan  # not a stage of this method
            cells.append(_fmt(v if v is not None else math.nan, digits))
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    reasons = [f"- **{METHOD_TITLES.get(m, m)}**: {rows[m]['reason']}" for m in methods if rows[m].get("reason")]
    return "\n".join(lines + ([""] + reasons if reasons else []))
