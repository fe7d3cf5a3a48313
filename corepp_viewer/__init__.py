"""corepp_viewer: the viser web app to inspect CoRe++ completions (``corepp-viewer``).

Presentation and interaction only: it imports the library (:mod:`corepp`), never the other way round.
Modules, each with one job:

- :mod:`~corepp_viewer.app` (server and start-up order, the CLI) and :mod:`~corepp_viewer.config`
  (:class:`ViewerConfig`, from which the CLI is generated);
- shared by all clients: :mod:`~corepp_viewer.state` (the dataset and the parts below),
  :mod:`~corepp_viewer.registry` (models), :mod:`~corepp_viewer.frames` (frame and completion caches),
  :mod:`~corepp_viewer.interpolation` (the latent line), :mod:`~corepp_viewer.results` (the long result rows
  and their summaries), :mod:`~corepp_viewer.evaluation` (the background evaluation),
  :mod:`~corepp_viewer.events` (the event bus), :mod:`~corepp_viewer.workers` (caches, workers);
- one per browser: :mod:`~corepp_viewer.session` and one component per tab in :mod:`corepp_viewer.tabs`,
  drawing through :mod:`~corepp_viewer.nodes`;
- helpers: :mod:`~corepp_viewer.scene` (images, geometry, cameras), :mod:`~corepp_viewer.charts`,
  :mod:`~corepp_viewer.serve` (safe server start), :mod:`~corepp_viewer.demo` (the built-in demo set),
  :mod:`~corepp_viewer.screenshot` (README screenshots).
"""

from __future__ import annotations

from corepp_viewer.app import ViewerApp, main
from corepp_viewer.config import ViewerConfig

__all__ = ["ViewerApp", "ViewerConfig", "main"]
