"""The viewer's charts and tables: the per-region RMSE bar chart (plotly) and markdown tables.

Everything here is computed from the evaluation's per-frame table with :func:`corepp.evaluate.summary_tables`,
so the chart shows exactly the numbers of ``summary_bands.csv``.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import pandas as pd

from corepp_viewer.state import METHOD_TITLES

_COLORS = {"corepp": "#1f77b4", "core": "#ff7f0e", "linear": "#7f7f7f"}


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


def best_band(bands: pd.DataFrame, method: str = "corepp") -> str | None:
    """The band with the lowest RMSE of ``method`` (None when no band has one)."""
    col = f"{method}_rmse_ml"
    if col not in bands or not bands[col].notna().any():
        return None
    return str(bands.loc[bands[col].idxmin(), "band"])


def band_counts(bands: pd.DataFrame, methods: Sequence[str]) -> list[str]:
    """Per band "evaluated/all": frames with a result of any method so far, of the band's frames (a partial
    table lists every frame, so the plain frame count would not move while the evaluation runs)."""
    total = [int(n) for n in bands["n_frames"]]
    done = [0] * len(total)
    for m in methods:
        col = f"{m}_n"
        if col in bands:
            done = [max(d, int(v)) for d, v in zip(done, bands[col].fillna(0))]
    return [f"{d}/{t}" if t else "0" for d, t in zip(done, total)]


def band_figure(bands: pd.DataFrame, methods: Sequence[str]):
    """Grouped bars of volume RMSE per image band, frame counts as text, the best CoRe++ band marked."""
    import plotly.graph_objects as go

    fig = go.Figure()
    x = list(bands["band"])
    for m in methods:
        col = f"{m}_rmse_ml"
        if col not in bands:
            continue
        counts = [f"n={int(n)}" if n else "" for n in bands.get(f"{m}_n", [0] * len(bands))]
        fig.add_bar(name=METHOD_TITLES.get(m, m), x=x, y=bands[col], marker_color=_COLORS.get(m),
                    hovertext=counts, hovertemplate="%{x}: %{y:.1f} ml (%{hovertext})<extra></extra>")
    # The counts sit in a row above the plot (not on the bars, which they would hide); the invisible trace
    # carries them for tests and hover.
    counts = band_counts(bands, methods)
    fig.add_scatter(name="frames", x=x, y=[0] * len(x), mode="markers", marker=dict(opacity=0), text=counts,
                    showlegend=False, hovertemplate="%{x}: %{text} frames<extra></extra>")
    for band, text in zip(x, counts):
        fig.add_annotation(x=band, y=1.0, yref="paper", yanchor="bottom", text=text, showarrow=False,
                           font=dict(size=9, color="#555"))
    best = best_band(bands)
    if best is not None:
        y = float(bands.loc[bands["band"] == best, "corepp_rmse_ml"].iloc[0])
        fig.layout.annotations = (dict(x=best, y=y, text="best", showarrow=True, arrowhead=2, ay=-30),
                                  *fig.layout.annotations)
    fig.update_layout(barmode="group", height=380, margin=dict(l=40, r=10, t=48, b=120),
                      title=dict(text="Volume RMSE per image band (ml)<br><sup>above the bars: frames evaluated / "
                                      "frames in the band</sup>", font=dict(size=12), y=0.98),
                      xaxis=dict(title="vertical position (px)", tickangle=-45), yaxis=dict(title="RMSE (ml)"),
                      legend=dict(orientation="h", y=-0.42, x=0))
    return fig


def group_markdown(table: pd.DataFrame, key: str, methods: Sequence[str]) -> str:
    """A summary table (``size_classes`` or ``cultivars``) as markdown: frames and RMSE per method."""
    cols = [(key.rstrip("s") if key != "size_classes" else "size_class", "group"), ("n_frames", "frames")]
    cols += [(f"{m}_rmse_ml", f"{METHOD_TITLES.get(m, m)} RMSE ml") for m in methods]
    return markdown_table(table, cols)


def metrics_markdown(rows: dict[str, dict[str, Any]], true_volume_ml: float | None) -> str:
    """The selected frame's readout: one column per method, one row per metric."""
    methods = list(rows)
    header = "| | " + " | ".join(METHOD_TITLES.get(m, m) for m in methods) + " |"
    lines = [header, "|---|" + "---|" * len(methods)]
    spec = [("status", "status", 0), ("volume_ml", "volume ml", 1), ("true", "true ml", 1), ("error_ml", "error ml", 1),
            ("chamfer_mm", "Chamfer mm", 2), ("precision", "precision %", 1), ("recall", "recall %", 1),
            ("fscore", "F-score %", 1), ("preprocess_ms", "preprocess ms", 1), ("encoder_ms", "encoder ms", 1),
            ("decoder_ms", "decoder ms", 1), ("meshing_ms", "meshing ms", 1), ("total_ms", "total ms", 1),
            ("source", "source", 0)]
    for key, title, digits in spec:
        cells = []
        for m in methods:
            v = true_volume_ml if key == "true" else rows[m].get(key, math.nan)
            cells.append(_fmt(v if v is not None else math.nan, digits))
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    reasons = [f"- **{METHOD_TITLES.get(m, m)}**: {rows[m]['reason']}" for m in methods if rows[m].get("reason")]
    return "\n".join(lines + ([""] + reasons if reasons else []))
