"""The viewer's tabs, one component each, and the tab bar that decides what the 3D view shows.

Each component is built from ``(client, state, ...)`` inside the container of its tab and owns its GUI
handles; :class:`~corepp_viewer.session.ClientSession` wires them together. ``client`` is the browser's
``viser.ClientHandle``; ``state`` is typed by a small :class:`typing.Protocol` in the tab's module naming what
that tab reads (``TubersState``, ``FrameState``, ...), which :class:`~corepp_viewer.state.SharedState` has: a tab
never imports the state, and its Protocol is the list of what a change to the state must keep.

Assigning an input handle's ``value`` (``slider.value = 3``, viser's documented way) carries
``# type: ignore[misc]``: viser 1.1.1 defines that property's setter after another method, so mypy sees a
read-only property. ``warn_unused_ignores`` points at each ignore once a viser release fixes it.

Why the tab bar is not ``gui.add_tab_group()``: in viser 1.1.1 the selected tab lives only in the browser
(``client/src/components/TabGroup.tsx`` keeps it in React state; no message reaches the server, and the tab
group handle has no callback). The server could not know which tab is in front, so the 3D view could not
follow it. :class:`TabBar` is a row of buttons (``gui.add_button_group``) whose clicks the server receives;
it shows the chosen tab's folder and hides the others, and the session shows that tab's scene.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import viser

TAB_NAMES: tuple[str, ...] = ("Tubers", "Frame", "Comparison", "Latent", "Regions")
LATENT_TABS = frozenset({"Latent"})  # tabs whose 3D view is the latent line; the others show the comparison


class TabBar:
    """Buttons that pick the tab in front, and one folder per tab (only the front one is shown).

    Args:
        gui: The client's GUI API.
        names: The tabs, in order; the first is in front at the start.
        on_change: Called with the new front tab's name after the folders switched.
    """

    def __init__(self, gui: viser.GuiApi, names: Sequence[str], on_change: Callable[[str], None]) -> None:
        self.names = tuple(names)
        self.on_change = on_change
        self.buttons = gui.add_button_group("Show", self.names)
        self.folders = {n: gui.add_folder(n, visible=(i == 0)) for i, n in enumerate(self.names)}
        self.current = self.names[0]
        self.buttons.on_click(lambda event: self.show(event.target.value))

    def show(self, name: str) -> None:
        """Bring tab ``name`` to the front (as clicking its button does)."""
        if name not in self.folders:
            raise ValueError(f"no tab {name!r}; tabs: {', '.join(self.names)}")
        for n, folder in self.folders.items():
            folder.visible = n == name
        self.current = name
        self.on_change(name)
