"""Read an EXR's RGB straight through the OpenEXR bindings (an independent reader, not ours)."""

from __future__ import annotations

import numpy as np


def read_exr_rgb(path) -> np.ndarray:
    """(H, W, 3) float32 from an EXR whose colour is stored as one RGB channel group or as R, G, B."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGB" in channels:
            return np.asarray(channels["RGB"].pixels, np.float32)
        return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], -1)
