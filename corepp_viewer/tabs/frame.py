"""The Frame tab: the selected frame's RGB with the mask outline, its colourised depth and the network input.

Images are downscaled before they go on the wire (a 1280x720 PNG per slider step would stall the page).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import viser

from corepp.errors import CoreppError
from corepp.records import Frame
from corepp_viewer import scene as sc
from corepp_viewer.frames import FrameCache


class FrameState(Protocol):
    """What the Frame tab reads from the shared state: the frame cache (pixels, preprocessing)."""

    @property
    def frames(self) -> FrameCache: ...


class FrameTab:
    """Args: ``client`` (its GUI is used), ``state`` (``state.frames`` reads and preprocesses)."""

    def __init__(self, client: viser.ClientHandle, state: FrameState) -> None:
        self.state = state
        gui = client.gui
        blank = np.zeros((10, 10, 3), np.uint8)
        self.img_rgb = gui.add_image(blank, label="RGB + mask outline", format="jpeg")
        self.img_depth = gui.add_image(blank, label="depth (colourised)", format="jpeg")
        self.depth_scale = gui.add_image(sc.depth_colorbar(0.0, 1.0), label="depth scale (mm from the camera)",
                                         format="png")
        self.img_net_rgb = gui.add_image(blank, label="network input: RGB", format="jpeg")
        self.img_net_depth = gui.add_image(blank, label="network input: depth (same colours: near blue, far red)",
                                           format="jpeg")
        self.notes = gui.add_markdown("")
        self.frame_name = ""
        self.depth_range_mm = (0.0, 0.0)  # the depths the colour scale spans now

    def show(self, frame: Frame) -> None:
        """Show ``frame``'s images (a frame that cannot be read says why instead)."""
        self.frame_name = frame.name
        try:
            im = self.state.frames.frame_images(frame)
        except CoreppError as err:
            self.notes.content = f"**cannot read this frame:** {err}"
            return
        self.img_rgb.image = sc.downscale(sc.rgb_with_mask_outline(im.rgb, im.mask))
        self.img_depth.image = sc.downscale(sc.colorize_depth(im.depth_mm))
        self.depth_range_mm = sc.depth_range_mm(im.depth_mm)
        self.depth_scale.image = sc.depth_colorbar(*self.depth_range_mm)
        try:
            pre = self.state.frames.preprocess(frame, "corepp")
            net_rgb, net_depth = sc.network_input_images(pre.tensor)
            self.img_net_rgb.image, self.img_net_depth.image = net_rgb, net_depth
            notes = "; ".join(pre.warnings)
            self.notes.content = f"preprocess notes: {notes}" if notes else ""
        except CoreppError as err:
            self.notes.content = f"**preprocessing failed:** {err}"
