"""The paper's event frame (Sec. III-B, Brebion et al. 2021): each step on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from evpr.core.errors import EmptyWindowError, EventValidationError, EvprError
from evpr.events.frame import (
    FORMULATIONS,
    FrameConfig,
    denoise,
    distance_transform,
    edge_image,
    event_frame,
    fill,
    formulate,
    neighbour_count,
    select_window,
    truncated_squared_distance,
)
from evpr.events.types import make_events


def ev(xy, t=None, p=None):
    xy = np.asarray(xy, dtype=np.int64).reshape(-1, 2)
    n = len(xy)
    t = np.arange(n) if t is None else np.asarray(t)
    p = np.ones(n) if p is None else np.asarray(p)
    return make_events(xy[:, 0], xy[:, 1], t, p)


def img(rows: str) -> np.ndarray:
    return np.array([[c == "#" for c in r] for r in rows.split()], dtype=np.uint8)


def random_events(rng, n, w, h, t_span=25_000):
    return make_events(
        rng.integers(0, w, n),
        rng.integers(0, h, n),
        np.sort(rng.integers(0, t_span, n)),
        rng.integers(0, 2, n),
    )


# --- config ---------------------------------------------------------------------------------


def test_defaults_are_the_papers():
    c = FrameConfig()
    assert (c.window_us, c.n_denoise, c.n_fill, c.formulation) == (25_000, 1, 4, "exponential")
    assert c.alpha == pytest.approx(6 / 5.541) and c.linear_bound_px == 6.0
    assert FrameConfig.from_dict(c.to_dict()) == c
    with pytest.raises(AttributeError):
        c.alpha = 2.0  # frozen


@pytest.mark.parametrize(
    "bad",
    [{"window_us": 0}, {"n_denoise": 5}, {"n_fill": 0}, {"formulation": "gauss"}, {"alpha": -1.0}],
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(EvprError, match=next(iter(bad))):
        FrameConfig(**bad)
    with pytest.raises(EvprError, match="unknown"):
        FrameConfig.from_dict({"windw_us": 1})


# --- step 1: window -------------------------------------------------------------------------


def test_window_is_open_at_start_closed_at_end():
    e = ev([[0, 0]] * 6, t=[0, 10, 25_000, 25_010, 50_000, 50_010])
    assert select_window(e, 25_000)["t"].tolist() == [50_000, 50_010]  # t_end = last: 25_010 out
    assert select_window(e, 25_000, t_end_us=50_000)["t"].tolist() == [25_010, 50_000]
    assert select_window(e, 25_000, t_end_us=25_010)["t"].tolist() == [25_000, 25_010]
    assert select_window(e, 25_000, t_end_us=25_000)["t"].tolist() == [10, 25_000]  # 0 is out
    assert select_window(e, 25_000, t_end_us=-1).size == 0
    assert select_window(e[:0], 25_000).size == 0


def test_frame_uses_only_the_window():
    # an isolated pair inside the window, a far pair just outside it (t == t_end - window)
    e = ev([[1, 1], [2, 1], [8, 5], [8, 6]], t=[0, 0, 100, 100])
    f = event_frame(e, 10, 8, FrameConfig(window_us=100), t_end_us=100)
    assert f[1, 1] == 255 and f[5, 8] == 0 and f[6, 8] == 0
    g = event_frame(e, 10, 8, FrameConfig(window_us=101), t_end_us=100)
    assert g[1, 1] == 0


# --- step 2: edge image ---------------------------------------------------------------------


def test_edge_image_marks_pixels_ignoring_polarity_and_count():
    e = ev([[0, 0], [0, 0], [3, 1], [4, 2], [3, 1]], p=[0, 1, 0, 1, 1])
    expect = np.zeros((3, 5), np.uint8)
    expect[0, 0] = expect[1, 3] = expect[2, 4] = 1
    out = edge_image(e, 5, 3)
    assert out.dtype == np.uint8 and out.shape == (3, 5)
    assert np.array_equal(out, expect)


# --- steps 3 and 4: denoise, fill ------------------------------------------------------------


def test_neighbour_count_interior():
    e = img("##... .#.#. ..#.. .....")
    assert neighbour_count(e).tolist() == [[1, 3, 0], [2, 0, 2]]


def test_denoise_hand_computed():
    e = img(
        """
        #....
        .#...
        ..##.
        .#...
        ....#
        """
    )
    # (1,1) and (3,1) have no 4-neighbour edge: removed; (2,2)-(2,3) keep each other;
    # (0,0) and (4,4) are on the border: left as they are
    expect = img("#.... ..... ..##. ..... ....#")
    assert np.array_equal(denoise(e, 1), expect)
    assert np.array_equal(denoise(e, 0), e)
    assert np.array_equal(denoise(e, 2), img("#.... ..... ..... ..... ....#"))
    assert denoise(e, 1) is not e and e[1, 1] == 1  # pure: input untouched


def test_fill_hand_computed():
    e = img(
        """
        .#.#.
        #.#.#
        .#.#.
        #...#
        .#.#.
        """
    )
    # with N_f = 4: (1,1) and (1,3) have 4 edge neighbours -> filled; (2,2), (3,1), (3,3): 3.
    # the border pixels (0,0), (0,2), (0,4), ... are never filled
    expect = img(".#.#. #####  .#.#. #...# .#.#.")
    assert np.array_equal(fill(e, 4), expect)
    expect3 = img(".#.#. ##### .###. ##.## .#.#.")
    assert np.array_equal(fill(e, 3), expect3)
    assert np.array_equal(fill(e, 5), e)


def test_denoise_then_fill_order():
    # five isolated pixels (diagonal neighbours do not count): all noise. Filled before
    # denoising, with N_f = 3, they would have created (1,2), (2,1), (2,3), (3,2).
    e = img("..... .#.#. ..#.. .#.#. .....")
    assert np.array_equal(fill(e, 3), img("..... .###. .###. .###. ....."))
    d = denoise(e, 1)
    assert not d[1:-1, 1:-1].any()
    assert np.array_equal(fill(d, 4), d)


def test_tiny_images_are_all_border():
    e = np.array([[1, 0, 1]], np.uint8)
    assert np.array_equal(denoise(e, 1), e) and np.array_equal(fill(1 - e, 1), 1 - e)


# --- step 5: distance ------------------------------------------------------------------------


@pytest.mark.parametrize("density", [0.0005, 0.01, 0.2])
@pytest.mark.parametrize("shape", [(260, 346), (7, 5), (1, 30)])
def test_distance_transform_is_exact(density, shape):
    rng = np.random.default_rng(7)
    e = (rng.random(shape) < density).astype(np.uint8)
    e[shape[0] // 2, shape[1] // 3] = 1
    d = distance_transform(e)
    assert d.dtype == np.float32 and d.shape == shape
    np.testing.assert_allclose(d, distance_transform_edt(e == 0), rtol=1e-6, atol=1e-5)


def test_distance_transform_without_edges():
    with pytest.raises(EmptyWindowError):
        distance_transform(np.zeros((4, 4), np.uint8))


@pytest.mark.parametrize("radius", [1, 4, 7, 10])
def test_truncated_squared_distance(radius):
    rng = np.random.default_rng(radius)
    e = (rng.random((60, 80)) < 0.004).astype(np.uint8)
    e[3, 5] = 1
    d2 = np.rint(distance_transform_edt(e == 0) ** 2).astype(int)
    v = truncated_squared_distance(e, radius).astype(int)
    near = d2 <= radius * radius
    assert np.array_equal(v[near], d2[near])
    assert (v[~near] > radius * radius).all()


# --- step 6: formulation ---------------------------------------------------------------------


def test_formulations_hand_computed():
    d = np.array([0.0, 1.0, math.sqrt(2), 3.0, 6.0, 100.0])
    alpha = 6 / 5.541
    expect_exp = [round(255 * (1 - math.exp(-x / alpha))) for x in d]
    assert formulate(d).tolist() == expect_exp == [0, 154, 186, 239, 254, 255]
    lin = formulate(d, FrameConfig(formulation="linear_bound")).tolist()
    assert lin == [0, 42, 60, 128, 255, 255]  # 42.5 -> 42, 127.5 -> 128: ties to even
    log_ = formulate(d, FrameConfig(formulation="logarithmic")).tolist()
    assert log_ == [round(255 * math.log1p(min(x, 6)) / math.log1p(6)) for x in d]
    assert formulate(d, FrameConfig(alpha=8.0)).tolist()[-1] == 255


# --- all steps -------------------------------------------------------------------------------


def reference_frame(events, w, h, cfg, t_end=None):
    """The six steps written plainly, with scipy's exact EDT."""
    win = select_window(events, cfg.window_us, t_end)
    e = np.zeros((h, w), np.uint8)
    e[win["y"], win["x"]] = 1
    d = e.copy()
    f = e.copy()
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            n = int(e[y - 1, x]) + e[y + 1, x] + e[y, x - 1] + e[y, x + 1]
            if e[y, x] and n < cfg.n_denoise:
                d[y, x] = 0
    f = d.copy()
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            n = int(d[y - 1, x]) + d[y + 1, x] + d[y, x - 1] + d[y, x + 1]
            if not d[y, x] and n >= cfg.n_fill:
                f[y, x] = 1
    return formulate(distance_transform_edt(f == 0), cfg)


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("n_denoise,n_fill", [(1, 4), (0, 5), (2, 3)])
@pytest.mark.parametrize("alpha", [6 / 5.541, 3.0])
def test_event_frame_matches_reference(formulation, n_denoise, n_fill, alpha):
    rng = np.random.default_rng(3)
    w, h = 40, 30
    events = random_events(rng, 500, w, h, t_span=40_000)
    bound = alpha * 5.541
    cfg = FrameConfig(
        n_denoise=n_denoise, n_fill=n_fill, formulation=formulation, alpha=alpha,
        linear_bound_px=bound, log_bound_px=bound,
    )  # fmt: skip
    out = event_frame(events, w, h, cfg, t_end_us=30_000)
    assert out.dtype == np.uint8 and out.shape == (h, w)
    assert np.array_equal(out, reference_frame(events, w, h, cfg, 30_000))


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_event_frame_full_size(formulation):
    rng = np.random.default_rng(11)
    events = random_events(rng, 3000, 346, 260)
    cfg = FrameConfig(formulation=formulation)
    out = event_frame(events, 346, 260, cfg)
    edges = fill(denoise(edge_image(events, 346, 260), 1), 4)
    assert np.array_equal(out, formulate(distance_transform_edt(edges == 0), cfg))
    assert (out[edges == 1] == 0).all() and out.max() == 255


def test_polarity_is_ignored():
    rng = np.random.default_rng(5)
    a = random_events(rng, 2000, 64, 48)
    b = a.copy()
    b["p"] = 1 - b["p"]
    assert np.array_equal(event_frame(a, 64, 48), event_frame(b, 64, 48))


def test_empty_window_and_all_noise_are_errors():
    with pytest.raises(EmptyWindowError, match="no events"):
        event_frame(ev([]), 10, 10)
    e = ev([[1, 1], [5, 5]], t=[0, 100_000])
    with pytest.raises(EmptyWindowError, match="no events"):
        event_frame(e, 10, 10, t_end_us=60_000)
    with pytest.raises(EmptyWindowError, match="denois"):  # isolated interior pixels only
        event_frame(ev([[2, 2], [6, 6]]), 10, 10)
    f = event_frame(ev([[2, 2], [6, 6]]), 10, 10, FrameConfig(n_denoise=0))
    assert f[2, 2] == 0 and f[6, 6] == 0


def test_border_event_survives_denoising():
    f = event_frame(ev([[0, 3]]), 8, 8)
    assert f[3, 0] == 0 and f[3, 1] == 154


def test_events_outside_the_sensor():
    with pytest.raises(EventValidationError, match="outside"):
        event_frame(ev([[3, 3], [10, 3]]), 10, 10)


@pytest.mark.parametrize("as_type", [np.bool_, lambda a: (a * 255).astype(np.uint8), np.int32])
def test_steps_accept_any_binary_image(as_type):
    e = img("..... .##.. .#... ..... ....#")
    conv = e.astype(np.bool_) if as_type is np.bool_ else (as_type(e) if callable(as_type) else e)
    assert np.array_equal(denoise(conv, 1), denoise(e, 1))
    assert np.array_equal(fill(conv, 2), img("..... .##.. .##.. ..... ....#"))
    assert np.array_equal(truncated_squared_distance(conv, 3), truncated_squared_distance(e, 3))
