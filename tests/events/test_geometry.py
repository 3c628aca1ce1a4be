"""Mapping events of another sensor onto the model grid: scale to cover, centre-crop."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EventValidationError
from evpr.events.frame import event_frame
from evpr.events.geometry import grid_transform, map_to_grid
from evpr.events.types import EVENT_DTYPE, make_events


def ev(x, y):
    n = len(x)
    return make_events(np.asarray(x), np.asarray(y), np.arange(n) * 10, np.arange(n) % 2)


def test_same_size_is_identity():
    e = ev([0, 5, 9], [0, 3, 7])
    assert map_to_grid(e, 10, 8, 10, 8) is e


def test_integer_downscale_is_floor_division():
    x = np.arange(640)
    e = ev(x, (x * 7) % 480)
    out = map_to_grid(e, 640, 480, 320, 240)
    assert out.dtype == EVENT_DTYPE and len(out) == 640
    assert np.array_equal(out["x"], x // 2) and np.array_equal(out["y"], ((x * 7) % 480) // 2)
    assert np.array_equal(out["t"], e["t"]) and np.array_equal(out["p"], e["p"])


@pytest.mark.parametrize(
    "sensor,grid,expect",
    [
        # 640x480 -> 346x260: s = max(0.5406, 0.5417) = 0.5417 (height covers), x cropped 1/3 px
        ((640, 480), (346, 260), (260 / 480, (640 * 260 / 480 - 346) / 2, 0.0)),
        # 1280x720 -> 346x260: s = 260/720, width 462.2 -> 58.1 px cut on each side
        ((1280, 720), (346, 260), (260 / 720, (1280 * 260 / 720 - 346) / 2, 0.0)),
        # 240x180 (4:3) -> 346x260 (up-scaling): s = 260/180 (height covers), 1/3 px cut in x
        ((240, 180), (346, 260), (260 / 180, (240 * 260 / 180 - 346) / 2, 0.0)),
    ],
)
def test_grid_transform(sensor, grid, expect):
    s, ox, oy = grid_transform(*sensor, *grid)
    assert (s, ox, oy) == pytest.approx(expect)
    assert sensor[0] * s >= grid[0] - 1e-9 and sensor[1] * s >= grid[1] - 1e-9  # covers
    assert ox >= 0 and oy >= 0


def test_centre_crop_drops_the_sides():
    # 1280x720 -> 346x260: x' = floor((x + 0.5) * 0.3611 - 58.11)
    e = ev([0, 160, 161, 640, 1118, 1119, 1279], [0, 360, 360, 360, 360, 360, 719])
    out = map_to_grid(e, 1280, 720, 346, 260)
    s, ox, _ = grid_transform(1280, 720, 346, 260)
    expect_x = np.floor((np.array([161, 640, 1118]) + 0.5) * s - ox).astype(int)
    assert out["x"].tolist() == expect_x.tolist() == [0, 173, 345]
    assert out["y"].tolist() == [130, 130, 130]
    assert out["t"].tolist() == [20, 30, 40]  # the events kept, in order


def test_mapped_events_always_fit_and_centre_maps_to_centre():
    rng = np.random.default_rng(0)
    for sensor in [(640, 480), (1280, 720), (320, 240), (346, 260), (1280, 800)]:
        w, h = sensor
        e = ev(rng.integers(0, w, 5000), rng.integers(0, h, 5000))
        out = map_to_grid(e, w, h, 346, 260)
        assert (out["x"] < 346).all() and (out["y"] < 260).all()
        c = map_to_grid(ev([w // 2], [h // 2]), w, h, 346, 260)
        assert abs(int(c["x"][0]) - 173) <= 1 and abs(int(c["y"][0]) - 130) <= 1


def test_distances_keep_their_scale():
    # an edge 2 px thick of a 692x520 sensor maps onto one 1-px column of the 346x260 grid
    x = np.repeat([200, 201], 520)
    y = np.tile(np.arange(520), 2)
    out = map_to_grid(ev(x, y), 692, 520, 346, 260)
    f = event_frame(out, 346, 260)
    assert (f[:, 100] == 0).all() and (f[5:-5, 101] == 154).all()


def test_bad_geometry():
    with pytest.raises(EventValidationError):
        map_to_grid(ev([1], [1]), 0, 10, 346, 260)
