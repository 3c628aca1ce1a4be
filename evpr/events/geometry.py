"""Map events from a sensor of another size onto the model's grid.

The paper's model is trained on DAVIS346 frames (346 x 260, Ji et al. Sec. IV-A). The distance
surface measures distances in pixels and saturates at ``d_sat = 6 px`` (Brebion et al. 2021),
so a query from another sensor must be brought onto the training grid *before* the frame is
built -- resizing the finished frame would change the distances' scale. The mapping is
"scale to cover, centre-crop to the aspect ratio":

* scale ``s = max(out_w / width, out_h / height)``, so the scaled sensor covers the grid;
* the scaled sensor is centred on the grid: offsets ``ox = (width * s - out_w) / 2``,
  ``oy = (height * s - out_h) / 2`` pixels are cut on each side of the longer axis;
* an event at pixel ``(x, y)`` (centre ``(x + 0.5, y + 0.5)``) goes to
  ``(floor((x + 0.5) * s - ox), floor((y + 0.5) * s - oy))``; events landing outside
  ``[0, out_w) x [0, out_h)`` are dropped.

With ``s = 1`` this is the identity; an integer down-scaling by ``k`` maps ``x`` to ``x // k``.
Up-scaling (``s > 1``) moves each event to one pixel of its ``s x s`` block and so leaves gaps
between neighbouring pixels; prefer a model grid no larger than the sensor.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import EventValidationError
from evpr.events.types import EVENT_DTYPE


def grid_transform(width: int, height: int, out_w: int, out_h: int) -> tuple[float, float, float]:
    """The scale and the crop offsets ``(s, ox, oy)`` of :func:`map_to_grid` (pixels)."""
    for name, value in (("width", width), ("height", height), ("out_w", out_w), ("out_h", out_h)):
        if int(value) != value or value <= 0:
            raise EventValidationError(f"{name} must be a positive integer, got {value!r}")
    s = max(out_w / width, out_h / height)
    return s, (width * s - out_w) / 2.0, (height * s - out_h) / 2.0


def map_to_grid(events: np.ndarray, width: int, height: int, out_w: int, out_h: int) -> np.ndarray:
    """Events of a ``width`` x ``height`` sensor mapped onto an ``out_w`` x ``out_h`` grid.

    Args:
        events: canonical structured array (N,) (:data:`EVENT_DTYPE`).
        width, height: the recording's sensor geometry, pixels.
        out_w, out_h: the model grid, pixels.

    Returns:
        A new canonical array (M,), M <= N, in the same (time) order, with ``t`` and ``p``
        unchanged and ``x < out_w``, ``y < out_h``. The input itself when the sizes match.
    """
    if (width, height) == (out_w, out_h):
        return events
    s, ox, oy = grid_transform(width, height, out_w, out_h)
    # float64 keeps (x + 0.5) * s - o exact enough for any sensor up to 65535 px
    x = np.floor((events["x"] + 0.5) * s - ox).astype(np.int64)
    y = np.floor((events["y"] + 0.5) * s - oy).astype(np.int64)
    keep = (x >= 0) & (x < out_w) & (y >= 0) & (y < out_h)
    out = np.empty(int(keep.sum()), dtype=EVENT_DTYPE)
    out["x"] = x[keep]
    out["y"] = y[keep]
    out["t"] = events["t"][keep]
    out["p"] = events["p"][keep]
    return out
