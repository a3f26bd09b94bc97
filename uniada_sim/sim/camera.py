"""The ego camera: highway-env's top-down render, rotated into the ego's frame.

highway-env draws the world axis-aligned. A policy that sees a curve as a
rotated road learns heading from the picture's orientation, so here the render
is rotated about the ego so that the ego's heading always points to the right
of the frame (+x of the image), with the ego at ``ego_position`` (fractions of
width and height; (0.3, 0.5) leaves 70% of the frame for the road ahead).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

#: highway-env's off-road ground colour; used to fill outside the rendered square.
GROUND_RGB = (100, 100, 100)


class BlackFrameError(RuntimeError):
    """The renderer returned a constant frame (for example all black)."""


def render_size(height: int, width: int, ego_position: tuple[float, float]) -> int:
    """Side [px] of the square render that covers the rotated crop at any heading."""
    fx, fy = ego_position
    reach = math.hypot(max(fx, 1 - fx) * width, max(fy, 1 - fy) * height)
    return 2 * math.ceil(reach) + 4


def check_frame(frame: np.ndarray) -> np.ndarray:
    """Raise :class:`BlackFrameError` for a constant frame, return the frame otherwise."""
    if frame.size == 0 or int(frame.max()) == int(frame.min()):
        value = int(frame.max()) if frame.size else None
        raise BlackFrameError(
            f"the renderer returned a constant frame (every pixel = {value}); a policy would see "
            "nothing. highway-env renders all-black frames when SDL_VIDEODRIVER=dummy is set: unset it "
            "(offscreen rendering needs no display).")
    return frame


def ego_view(square: np.ndarray, heading: float, height: int, width: int,
             ego_position: tuple[float, float]) -> np.ndarray:
    """Rotate a square render centred on the ego so that ``heading`` [rad] points to +x.

    ``square`` is S×S×3 uint8 with the ego at its centre, in highway-env's
    world axes (x right, y down, heading measured from x towards y). Returns
    ``height``×``width``×3 uint8 with the ego at ``ego_position``.
    """
    s = square.shape[0]
    c = (s - 1) / 2.0
    ex, ey = ego_position[0] * width - 0.5, ego_position[1] * height - 0.5
    cos, sin = math.cos(heading), math.sin(heading)
    # Inverse map: source = R(heading) @ (dst - ego) + centre.
    m = np.array([[cos, -sin, c - cos * ex + sin * ey],
                  [sin, cos, c - sin * ex - cos * ey]], dtype=np.float64)
    return cv2.warpAffine(square, m, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=GROUND_RGB)


def steering_arrow(camera: dict, width: int, height: int, angle: float, length: float):
    """(origin, vector) [px] of an arrow that shows a steering ``angle`` [rad] in a frame of the scenario's
    ``camera``: from the ego along its heading turned by the angle (+ turns right, towards highway-env's +y).
    Top view: from the ego at ``ego_position``, heading to the right of the frame; dashcam: from the bottom
    centre, heading up the frame. ``length`` [px].

    >>> steering_arrow({"view": "dashcam"}, 200, 88, 0.0, 40.0)
    ((100.0, 87.0), (0.0, -40.0))
    >>> [round(v, 3) for v in steering_arrow({"view": "topdown", "ego_position": [0.25, 0.5]}, 128, 64, 0.0, 40.0)[1]]
    [40.0, 0.0]
    """
    if camera.get("view") == "dashcam":
        return (width / 2, height - 1.0), (length * math.sin(angle), -length * math.cos(angle))
    ex, ey = camera["ego_position"]
    return (ex * width, ey * height), (length * math.cos(angle), length * math.sin(angle))
