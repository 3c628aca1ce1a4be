"""The edge check (evpr.events.edges): synthetic scenes whose edges are known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evpr.events.edges import (
    EdgeConfig,
    EdgeConfigError,
    edge_costs,
    frame_edges,
    image_edges,
    pack_edges,
    shortlist_edge_costs,
    unpack_edges,
)
from evpr.events.frame import FORMULATIONS, FrameConfig, event_frame
from evpr.events.types import make_events

W, H = 120, 80  # the event frame grid of these tests; the check's grid is 60 x 40


def scene(boxes, colour=(200, 200, 200), size=(W, H)) -> np.ndarray:
    """A BGR image: filled boxes (x0, y0, x1, y1 in frame-grid pixels) on a dark ground."""
    sx, sy = size[0] / W, size[1] / H
    img = np.full((size[1], size[0], 3), 30, np.uint8)
    for x0, y0, x1, y1 in boxes:
        pt0, pt1 = (round(x0 * sx), round(y0 * sy)), (round(x1 * sx), round(y1 * sy))
        cv2.rectangle(img, pt0, pt1, colour, thickness=-1)
    return img


def outline_events(boxes) -> np.ndarray:
    """Events on the outlines of ``boxes``: what a moving camera sees of their edges."""
    xs, ys = [], []
    for x0, y0, x1, y1 in boxes:
        for x in range(x0, x1 + 1):
            xs += [x, x]
            ys += [y0, y1]
        for y in range(y0, y1 + 1):
            xs += [x0, x1]
            ys += [y, y]
    n = len(xs)
    return make_events(
        np.array(xs), np.array(ys), np.linspace(0, 20_000, n).astype(int), np.ones(n)
    )


def query_edges(boxes, formulation="exponential") -> np.ndarray:
    cfg = FrameConfig(n_denoise=0, formulation=formulation)
    return frame_edges(event_frame(outline_events(boxes), W, H, cfg, t_end_us=20_000))


HERE = [(20, 20, 50, 60), (70, 10, 100, 50)]
ELSEWHERE = [(5, 40, 25, 70), (40, 5, 60, 30)]


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_frame_edges_are_the_events_on_the_half_grid(formulation):
    e = query_edges(HERE, formulation)
    assert e.shape == (H // 2, W // 2) and e.dtype == bool
    assert e[10, 10:26].all()  # the top side of the first box, y = 20 -> 10
    assert not e[20, 12:24].any()  # its inside has no event
    assert not e[0:5, 0:5].any()


@pytest.mark.parametrize("size", [(W, H), (2 * W, 2 * H), (300, 200)])
def test_image_edges_outline_the_boxes_at_any_image_size(size):
    e = image_edges(scene(HERE, size=size), (W, H))
    assert e.shape == (H // 2, W // 2)
    # top and left sides of the first box (y = 20, x = 20 -> 10 on the grid, or the pixel
    # before: Canny marks the steeper side of the step)
    assert e[9:11, 12:24].any(axis=0).all() and e[14:28, 9:11].any(axis=1).all()
    assert not e[12:28, 12:23].any()  # the flat inside
    assert not e[35:, 0:5].any()  # the flat ground


def test_the_matching_image_costs_least_whatever_its_colour():
    q = query_edges(HERE)
    cands = np.stack(
        [
            image_edges(scene(HERE), (W, H)),
            image_edges(scene(HERE, colour=(40, 90, 220)), (W, H)),  # repainted: same edges
            image_edges(scene(ELSEWHERE), (W, H)),  # a look-alike with other outlines
        ]
    )
    c = edge_costs(q, cands)
    assert c.shape == (3,) and c.dtype == np.float32
    assert c[0] < 0.6 and c[1] < 0.6
    assert c[2] > 3 * max(c[0], c[1])


def test_a_small_offset_is_found_by_the_shift_search_a_large_one_is_not():
    q = query_edges(HERE)
    near = [(x0 + 4, y0 + 2, x1 + 4, y1 + 2) for x0, y0, x1, y1 in HERE]  # 2, 1 grid px
    far = [(x0 + 20, y0, x1 + 20, y1) for x0, y0, x1, y1 in HERE]  # 10 grid px
    base, shifted, moved = edge_costs(
        q, np.stack([image_edges(scene(b), (W, H)) for b in (HERE, near, far)])
    )
    assert shifted < base + 0.3
    assert moved > base + 1.5
    no_shift = EdgeConfig(shifts_x=(0,), shifts_y=(0,))
    _, unshifted, _ = edge_costs(
        q, np.stack([image_edges(scene(b), (W, H)) for b in (HERE, near, far)]), no_shift
    )
    assert unshifted > shifted


def test_no_edges_cost_the_cap_and_windows_average():
    cfg = EdgeConfig()
    blank = np.zeros((1, H // 2, W // 2), bool)
    q = query_edges(HERE)
    assert edge_costs(q, blank, cfg)[0] == pytest.approx(cfg.cap_px)
    img = image_edges(scene(HERE), (W, H))[None]
    no_events = np.zeros_like(q)  # an edgeless query: every distance is the cap
    assert edge_costs(no_events, img, cfg)[0] == pytest.approx(cfg.cap_px)
    both = edge_costs(np.stack([q, no_events]), img, cfg)[0]
    assert both == pytest.approx((edge_costs(q, img, cfg)[0] + cfg.cap_px) / 2, rel=1e-5)
    assert edge_costs(q, np.zeros((0, H // 2, W // 2), bool)).shape == (0,)


def test_shapes_must_agree():
    with pytest.raises(EdgeConfigError, match="disagree"):
        edge_costs(np.zeros((10, 10), bool), np.zeros((2, 10, 11), bool))
    with pytest.raises(EdgeConfigError, match=r"\(H, W\)"):
        frame_edges(np.zeros((2, 3, 4), np.uint8))
    with pytest.raises(EdgeConfigError, match="uint8"):
        image_edges(np.zeros((4, 4), np.float32), (4, 4))


def test_shortlist_costs_are_the_per_query_costs():
    rng = np.random.default_rng(0)
    db = rng.random((6, 12, 16)) > 0.8
    q = rng.random((3, 12, 16)) > 0.8
    ranked = np.array([[0, 3, 5], [2, 2, 1], [4, 0, 3]])
    got = shortlist_edge_costs(q, db, ranked)
    for i in range(3):
        np.testing.assert_allclose(got[i], edge_costs(q[i], db[ranked[i]]), rtol=1e-6)


@pytest.mark.parametrize("width", [1, 8, 13, 173])
def test_pack_unpack_round_trip(width):
    e = np.random.default_rng(width).random((3, 5, width)) > 0.5
    packed = pack_edges(e)
    assert packed.dtype == np.uint8 and packed.shape == (3, 5, (width + 7) // 8)
    np.testing.assert_array_equal(unpack_edges(packed, width), e)


@pytest.mark.parametrize(
    "kw",
    [
        {"downsample": 0},
        {"canny_low": 50, "canny_high": 10},
        {"blur_px": 4},
        {"cap_px": 0},
        {"shifts_x": ()},
        {"shifts_y": (0.5,)},
    ],
)
def test_config_rejects_bad_values(kw):
    with pytest.raises(EdgeConfigError):
        EdgeConfig(**kw)


def test_config_round_trips_and_rejects_unknown_keys():
    cfg = EdgeConfig(downsample=3, shifts_x=(-2, 0, 2))
    assert EdgeConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.grid(346, 260) == (115, 86) and EdgeConfig().grid(346, 260) == (173, 130)
    with pytest.raises(EdgeConfigError, match="unknown"):
        EdgeConfig.from_dict({**cfg.to_dict(), "colour": True})
