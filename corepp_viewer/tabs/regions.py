"""The Regions tab: per image band, size class and cultivar, from the results rows so far.

With ground truth: the volume RMSE per band (the best CoRe++ band marked) and the size-class and cultivar
tables. For a ``corepp predict`` output (no ground truth) there is no error to show: the median predicted
volume per band and per cultivar instead, said as such.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import pandas as pd
import viser

from corepp.bands import BAND_LABELS
from corepp.records import Frame
from corepp_viewer import charts
from corepp_viewer.results import TABLE_METHODS, ResultsTable


class RegionsState(Protocol):
    """What the Regions tab reads from the shared state: the results so far and how many frames there are."""

    @property
    def results(self) -> ResultsTable | None: ...

    @property
    def frames_by_name(self) -> Mapping[str, Frame]: ...

    def frames_evaluated(self) -> int: ...

    def results_complete(self) -> bool: ...


def _empty_bands() -> pd.DataFrame:
    return pd.DataFrame({"band": list(BAND_LABELS), "method": "corepp", "n": 0, "n_frames": 0,
                         "rmse_ml": float("nan"), "median_volume_ml": float("nan")})


class RegionsTab:
    """Args: ``client`` (its GUI is used), ``state`` (``state.results``, ``state.frames_by_name``).

    Attributes:
        shown_rows: Rows of the table shown now (-1 before any; tests wait on it).
    """

    def __init__(self, client: viser.ClientHandle, state: RegionsState) -> None:
        self.state = state
        gui = client.gui
        self.band_plot = gui.add_plotly(charts.band_figure(_empty_bands(), TABLE_METHODS), aspect=1.3)
        self.size_md = gui.add_markdown("")
        self.cultivar_md = gui.add_markdown("")
        self.shown_rows = -1

    def refresh(self) -> None:
        """Redraw from the newest table (a partial table says how far it is)."""
        st = self.state
        table = st.results
        if table is None:
            self.size_md.content = "*Size classes and cultivars appear as the evaluation finishes frames.*"
            return
        n, total = st.frames_evaluated(), len(st.frames_by_name)
        done = "evaluated" if table.ground_truth else "predicted"
        live = "" if st.results_complete() else (f"*{n} of {total} frames {done} so far; this tab fills in "
                                                  "as rows arrive.*\n\n")
        methods = table.methods
        try:
            bands = table.summary("band")
            if table.ground_truth:
                sizes = table.summary("size_class")
            cultivars = table.summary("cultivar")
        except (KeyError, ValueError) as err:  # never a raw message on the page; the console says it
            print(f"corepp-viewer: region tables: {type(err).__name__}: {err}")
            self.size_md.content = live + "*The region tables cannot be made from these rows yet.*"
            return
        if table.ground_truth:
            self.band_plot.figure = charts.band_figure(bands, methods)
            best = charts.best_band(bands)
            self.size_md.content = (f"{live}**Best CoRe++ band:** {best or '–'} ({n} frames evaluated)\n\n"
                                    "**Size classes**\n\n" + charts.group_markdown(sizes, "size_class", methods))
            self.cultivar_md.content = "**Cultivars**\n\n" + charts.group_markdown(cultivars, "cultivar", methods)
        else:
            self.band_plot.figure = charts.band_figure(bands, methods, value="median_volume_ml")
            self.size_md.content = (f"{live}**No ground truth** (a `corepp predict` output): errors per band "
                                    f"cannot be computed; shown is the median predicted volume ({n} frames "
                                    "predicted).")
            self.cultivar_md.content = ("**Cultivars** (median predicted ml)\n\n" +
                                        charts.group_markdown(cultivars, "cultivar", methods,
                                                              value="median_volume_ml"))
        self.shown_rows = table.n_rows
