import math

import numpy as np
import pytest

from uniada_sim.sim.camera import BlackFrameError, check_frame, ego_view, render_size


def _square_with_marker(heading, s=101, dist=20):
    sq = np.full((s, s, 3), 100, np.uint8)
    c = (s - 1) / 2
    x, y = c + dist * math.cos(heading), c + dist * math.sin(heading)
    sq[int(round(y)) - 1:int(round(y)) + 2, int(round(x)) - 1:int(round(x)) + 2] = 255
    return sq


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, -2.0, math.pi])
def test_heading_always_points_right(heading):
    h, w, pos = 40, 80, (0.3, 0.5)
    s = render_size(h, w, pos)
    view = ego_view(_square_with_marker(heading, s), heading, h, w, pos)
    ys, xs = np.nonzero(view[..., 0] > 200)
    ego_x, ego_y = pos[0] * w - 0.5, pos[1] * h - 0.5
    assert abs(xs.mean() - (ego_x + 20)) < 1.0 and abs(ys.mean() - ego_y) < 1.0


def test_render_size_covers_every_rotation():
    h, w, pos = 64, 128, (0.3, 0.5)
    s = render_size(h, w, pos)
    sq = np.random.default_rng(0).integers(0, 255, (s, s, 3), dtype=np.uint8)
    sq[0, :] = sq[-1, :] = sq[:, 0] = sq[:, -1] = 7  # border marker never reaches the crop
    for heading in np.linspace(-math.pi, math.pi, 17):
        view = ego_view(sq, heading, h, w, pos)
        assert view.shape == (h, w, 3) and view.dtype == np.uint8
        assert not (view == (100, 100, 100)).all(axis=-1).any()  # no fill colour from outside


def test_constant_frames_are_rejected():
    with pytest.raises(BlackFrameError, match="SDL_VIDEODRIVER=dummy"):
        check_frame(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(BlackFrameError, match="every pixel = 100"):
        check_frame(np.full((8, 8, 3), 100, np.uint8))
    frame = np.zeros((8, 8, 3), np.uint8)
    frame[0, 0, 0] = 1
    assert check_frame(frame) is frame
