"""``render.remap``: ``cv2.remap`` without OpenCV's SHRT_MAX limit on the source's size (long
routes: the coarse irradiance of a 17 km route is 34 k columns wide)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evpr.datasets.simulate.render import REMAP_LIMIT, remap


def _maps(rng, h, w, shape=(21, 31)):
    """Float32 maps over the source and around it: inside, across every edge, far outside,
    on fixed-point ties (multiples of 1/64) and on half texels (the ties of INTER_NEAREST).
    Finite only: OpenCV's result at NaN or inf depends on the neighbouring lookups."""
    mx = rng.uniform(-3, w + 2, shape)
    my = rng.uniform(-3, h + 2, shape)
    mx[:5] = np.round(mx[:5] * 64) / 64
    my[:, :5] = np.round(my[:, :5] * 64) / 64
    mx[5, :4], my[6, :4] = [-1.0, -0.5, w - 0.5, w - 1.0], [-1.0, -0.5, h - 0.5, h - 1.0]
    mx[7, :4], my[8, :4] = [1e6, -1e6, 4e4, -4e4], [1e6, -1e6, 4e4, -4e4]
    mx[9:12] = np.floor(mx[9:12]) + 0.5
    my[12:15] = np.floor(my[12:15]) + 0.5
    return mx.astype(np.float32), my.astype(np.float32)


@pytest.mark.parametrize(
    ("dtype", "channels"),
    [
        (np.uint8, 0),
        (np.uint8, 3),
        (np.uint8, 4),
        (np.float32, 0),
        (np.float32, 2),
        (np.float32, 3),
    ],
)
@pytest.mark.parametrize("interp", [cv2.INTER_LINEAR, cv2.INTER_NEAREST, cv2.INTER_CUBIC])
@pytest.mark.parametrize("limit", [24, 100, 400])
def test_cropped_remap_equals_plain_remap(dtype, channels, interp, limit, monkeypatch):
    """Forced onto the crop path (a lowered ``limit``: 100 crops the local maps, 24 splits
    the destination too; 400 is the plain path), the result is the plain ``cv2.remap`` of
    the whole source, byte for byte."""
    plain, sources = cv2.remap, []

    def spy(src, *a):
        sources.append(src.shape[:2])
        return plain(src, *a)

    monkeypatch.setattr(cv2, "remap", spy)
    rng = np.random.default_rng([channels, interp, limit])
    h, w = 30, 300
    shape = (h, w, channels) if channels else (h, w)
    src = (rng.random(shape) * (255 if dtype == np.uint8 else 1e4)).astype(dtype)
    for win in (slice(None), slice(100, None), slice(None, 120)):  # local maps, as the renderer
        mx, my = _maps(rng, h, w)
        if win.start:
            mx = np.where(np.isfinite(mx), np.abs(mx) % 50 + 150, mx).astype(np.float32)
        elif win.stop:
            mx = np.where(np.isfinite(mx), np.abs(mx) % 40 - 2, mx).astype(np.float32)
        want = plain(src, mx, my, interp)
        sources.clear()
        got = remap(src, mx, my, interp, limit=limit)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert got.tobytes() == want.tobytes()
        if limit >= 400:
            assert sources == [(h, w)]
        else:  # crops, all under the limit; one crop for the local maps at 100
            assert sources and all(max(s) < limit for s in sources)
            local = win != slice(None)
            assert len(sources) == 1 if limit == 100 and local else len(sources) > 1
    # nothing in the source: the border value (two arrays: OpenCV 5.1 misreads one passed twice)
    fx, fy = np.full((4, 5), -50, np.float32), np.full((4, 5), 7, np.float32)
    assert remap(src, fx, fy, interp, limit=limit).tobytes() == plain(src, fx, fy, interp).tobytes()
    assert not remap(src, fx, fy, interp, limit=limit).any()


def test_plain_remap_below_the_limit_and_a_source_past_it():
    """Below the limit ``remap`` is ``cv2.remap``; a source wider than SHRT_MAX (which OpenCV
    refuses) reads what a copy of the same texels would give."""
    rng = np.random.default_rng(0)
    tile = rng.random((8, 500, 3)).astype(np.float32)
    big = np.tile(tile, (1, -(-(REMAP_LIMIT + 8000) // 500), 1))  # 40 000 columns
    assert big.shape[1] > REMAP_LIMIT
    with pytest.raises(cv2.error):
        cv2.remap(big, np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32), 1)
    mx = (np.round(rng.uniform(10, 480, (60, 70)) * 256) / 256).astype(np.float32)  # + 500 k: exact
    my = rng.uniform(0, 7, (60, 70)).astype(np.float32)
    want = cv2.remap(tile, mx, my, cv2.INTER_LINEAR)
    assert remap(tile, mx, my).tobytes() == want.tobytes()
    for k in (0, 40, 70, 79):  # copies of the tile, up to the last one (past 32767)
        got = remap(big, mx + np.float32(500 * k), my)
        assert got.tobytes() == want.tobytes(), k


def test_samples_rendered_through_crops_are_the_same_bytes(monkeypatch):
    """With the limit lowered below the tiny route's coarse irradiance (~1700 columns) and its
    atlas windows (~1550), every remap of the renderer goes through crops: the samples (DVS
    events, APS and RGB frames; daytime: sun and shadows, night: headlights, emission) are
    byte for byte the ones of the plain path, as a route past SHRT_MAX gets them."""
    from evpr.datasets.simulate import PRESETS, render
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.worldgen import build_world

    p = PRESETS["tiny"]
    layout = R.plan_places(p.places, p.spacing_m, p.test_min_m, p.val_frac, p.gap_m)
    world, route = build_world(layout.length_m, 0), R.Route(layout.length_m, 0)
    cfg = G.RenderConfig(seed=0, traverses=p.traverses, vehicles=p.vehicles)
    assert route_cols(world) > 1200
    plain = G.SampleRenderer(world, route, cfg)
    want = {(t, k): plain.sample(t, k, float(layout.s[k])) for t in p.traverses for k in (0, 31)}
    monkeypatch.setattr(render, "REMAP_LIMIT", 600)
    cropped, into = [], render._remap_into

    def spy(out, src, *a):
        cropped.append(src.shape[1])
        return into(out, src, *a)

    monkeypatch.setattr(render, "_remap_into", spy)
    crops = G.SampleRenderer(world, route, cfg)
    for (t, k), w in want.items():
        got = crops.sample(t, k, float(layout.s[k]))
        for key in ("rgb", "aps", "events"):
            assert got[key].tobytes() == w[key].tobytes(), (t, k, key)
    assert route_cols(world) in cropped and len(cropped) > 100


def route_cols(world) -> int:
    """Columns of the route's coarse irradiance."""
    from evpr.datasets.simulate import illumination as IL

    return -(-world.atlas_rgb.shape[1] // IL.COARSE)
