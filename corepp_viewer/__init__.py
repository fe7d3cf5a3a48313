"""corepp_viewer: the viser web app to inspect CoRe++ completions (``corepp-viewer``).

Presentation and interaction only: it imports the library (:mod:`corepp`), never the other way round.
Modules, each with one job: :mod:`~corepp_viewer.app` (CLI, server, start-up order),
:mod:`~corepp_viewer.state` (dataset, models and caches shared by all clients; the background evaluation),
:mod:`~corepp_viewer.panels` (one client's GUI, scene and selection), :mod:`~corepp_viewer.scene` (image and
geometry helpers), :mod:`~corepp_viewer.charts` (region chart and tables), :mod:`~corepp_viewer.demo`
(the built-in synthetic demo set).
"""

from __future__ import annotations

from corepp_viewer.app import ViewerApp, ViewerConfig, main

__all__ = ["ViewerApp", "ViewerConfig", "main"]
