"""``evpr events frames``: the frame schedule over a streamed recording, and the PNG output."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from evpr.core.errors import EvprError
from evpr.events import frames_cli
from evpr.events.frame import FrameConfig, event_frame
from evpr.events.types import EventStream, make_events

W, H = 32, 24


def recording(t_first=1_000, t_last=101_000, n=4000, seed=0):
    """A horizontal bar of events sweeping down a W x H sensor between t_first and t_last."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t_first, t_last + 1, n))
    t[0], t[-1] = t_first, t_last
    y = 2 + ((t - t_first) * (H - 4) // (t_last - t_first + 1))
    x = rng.integers(2, W - 2, n)
    return make_events(x, y, t, rng.integers(0, 2, n))


def chunks(events, edges_us):
    """EventStreams split at the given times (each chunk: edge_k < t <= edge_k+1)."""
    bounds = np.searchsorted(events["t"], edges_us, side="right")
    parts = np.split(events, bounds)
    return [EventStream(p, W, H) for p in parts]


@pytest.mark.parametrize("every_us", [None, 10_000, 40_000])
@pytest.mark.parametrize("split", ["one", "ragged", "ties"])
def test_schedule_does_not_depend_on_chunking(every_us, split):
    ev = recording()
    if split == "one":
        streams = [EventStream(ev, W, H)]
    elif split == "ragged":
        streams = chunks(ev, [3_000, 3_001, 27_777, 60_000, 99_999])
    else:  # cut between events that share a timestamp, which is also a frame end
        k = int(np.searchsorted(ev["t"], 75_999))
        ev["t"][k - 10 : k + 10] = 75_999
        streams = [EventStream(ev[:k], W, H), EventStream(ev[k:], W, H)]
    cfg = FrameConfig()
    frames = list(frames_cli.iter_frames(streams, cfg, every_us))
    every = every_us or cfg.window_us
    ends = [t for _, t, _ in frames]
    expect = list(range(1_000 - 1 + 25_000, 101_000 + 1, every))
    assert ends == expect  # no window is empty here
    assert [k for k, _, _ in frames] == list(range(len(expect)))
    for _, t_end, f in frames:
        assert np.array_equal(f, event_frame(ev, W, H, cfg, t_end_us=t_end))


def test_first_window_holds_the_first_event_and_short_recordings():
    ev = make_events(np.array([5, 5, 6]), np.array([5, 6, 6]), np.array([0, 10, 20]), np.ones(3))
    frames = list(frames_cli.iter_frames([EventStream(ev, W, H)], FrameConfig(window_us=21)))
    assert [(k, t) for k, t, _ in frames] == [(0, 20)]  # (-1, 20]: all three events
    (_, _, f) = frames[0]
    assert f[5, 5] == f[6, 5] == f[6, 6] == 0
    frames = list(frames_cli.iter_frames([EventStream(ev, W, H)], FrameConfig(window_us=1000)))
    assert [(k, t) for k, t, _ in frames] == [(0, 20)]  # shorter than a window: at the last event


def test_empty_windows_are_skipped_and_counted():
    a = recording(0, 30_000, 1000)
    b = recording(200_000, 230_000, 1000, seed=1)
    stats = {}
    streams = [EventStream(np.concatenate([a, b]), W, H)]
    frames = list(frames_cli.iter_frames(streams, FrameConfig(), 25_000, stats=stats))
    # windows 2..7 hold no events; window 9 would end after the last event: not in the schedule
    assert [k for k, _, _ in frames] == [0, 1, 8]
    assert stats == {"events": 2000, "empty": 6}


def test_grid_and_hot_pixels_are_applied(tmp_path):
    ev = recording()
    ev = ev[ev["t"] <= 40_000]
    hot = np.array([[2, 2]])
    out = list(
        frames_cli.iter_frames([EventStream(ev, W, H)], FrameConfig(), grid=(16, 12), hot=hot)
    )
    from evpr.events.geometry import map_to_grid
    from evpr.events.hotpixels import drop_pixels

    expect = event_frame(
        map_to_grid(drop_pixels(ev, W, H, hot), W, H, 16, 12), 16, 12, t_end_us=25_999
    )
    assert out[0][2].shape == (12, 16) and np.array_equal(out[0][2], expect)


@pytest.fixture
def fake_reader(monkeypatch):
    """Stand in for evpr.events.readers: ``iter_windows`` over an in-memory recording."""
    from evpr.events import readers

    calls = []

    def iter_windows(path, window_us, sensor=None):
        calls.append((str(path), window_us, sensor))
        ev = recording()
        t0 = int(ev["t"][0]) - 1
        edges = list(range(t0 + window_us, int(ev["t"][-1]) + window_us, window_us))
        return iter(chunks(ev, edges))

    monkeypatch.setattr(readers, "iter_windows", iter_windows, raising=False)
    return calls


def test_main_writes_pngs_and_manifest(tmp_path, fake_reader):
    src = tmp_path / "rec.npz"
    src.write_bytes(b"x")
    out = frames_cli.main(src, tmp_path / "frames", every_ms=20, sensor="32x24", hot_pixels=True)
    doc = json.loads((out / "frames.json").read_text())
    names = [f["file"] for f in doc["frames"]]
    assert names[0] == "frame_000000_t25999.png" and len(names) == 4  # 25999 + 20000 k <= 101000
    assert sorted(p.name for p in out.glob("frame_*.png")) == names
    png = cv2.imread(str(out / names[1]), cv2.IMREAD_UNCHANGED)
    expect = event_frame(recording(), W, H, t_end_us=doc["frames"][1]["t_end_us"])
    assert png.dtype == np.uint8 and np.array_equal(png, expect)
    assert doc["params"]["every_us"] == 20_000 and doc["events_read"] == 4000
    assert all(c[2] == "32x24" for c in fake_reader)
    # same parameters again: nothing to do; other parameters: needs --overwrite
    n_calls = len(fake_reader)
    frames_cli.main(src, out, every_ms=20, sensor="32x24", hot_pixels=True)
    assert len(fake_reader) == n_calls
    with pytest.raises(EvprError, match="overwrite"):
        frames_cli.main(src, out, formulation="linear_bound")
    frames_cli.main(src, out, formulation="linear_bound", max_frames=2, overwrite=True)
    assert len(list(out.glob("frame_*.png"))) == 2


def test_cli_parser_and_errors(tmp_path, fake_reader):
    parser = argparse.ArgumentParser(prog="evpr events")
    frames_cli.add_frames_parser(parser.add_subparsers())
    src = tmp_path / "rec.txt"
    src.write_text("0 1 1 1\n")
    args = parser.parse_args(
        ["frames", str(src), "--out", str(tmp_path / "f"), "--window-ms", "30"]
    )
    assert args.func(args) == 0
    assert (
        json.loads((tmp_path / "f" / "frames.json").read_text())["params"]["frame"]["window_us"]
        == 30_000
    )
    for argv, match in [
        (["frames", str(tmp_path / "nope"), "--out", str(tmp_path / "g")], "no such file"),
        (["frames", str(src), "--out", str(tmp_path / "g"), "--every-ms", "0"], "every"),
        (["frames", str(src), "--out", str(tmp_path / "g"), "--grid", "3x"], "grid"),
        (["frames", str(src), "--out", str(tmp_path / "g"), "--n-fill", "0"], "n_fill"),
    ]:
        args = parser.parse_args(argv)
        with pytest.raises(EvprError, match=match):
            args.func(args)


def test_real_recording(tmp_path, real_events_dir):
    from evpr.events import readers

    if not hasattr(readers, "iter_windows"):
        pytest.skip("evpr.events.readers.iter_windows is not there yet")
    src = real_events_dir / "rpg_shapes_rotation_davis240c.txt"
    out = frames_cli.main(src, tmp_path / "shapes", sensor="240x180")
    doc = json.loads((out / "frames.json").read_text())
    # 2,097,134 .. 2,195,729 us: frame ends 2,122,133 + 25,000 k <= 2,195,729 -> 3 frames
    assert [f["t_end_us"] for f in doc["frames"]] == [2_122_133, 2_147_133, 2_172_133]
    f = cv2.imread(str(out / doc["frames"][0]["file"]), cv2.IMREAD_UNCHANGED)
    assert f.shape == (180, 240) and (f == 0).sum() > 100 and f.max() == 255
    assert doc["skipped_empty"] == 0 and doc["events_read"] == 20_000


@pytest.mark.parametrize(
    ("name", "geometry"),
    [
        ("rpg_shapes_rotation_davis240c.txt", (240, 180)),  # no header: the events' bounds
        ("evt2_sparklers_gen3_640x480.raw", (640, 480)),  # % plugin_name hal_plugin_gen3_fx3
        ("dvxplorer_320x240.aedat4", (320, 240)),
        ("ros1_event_packets_evt3_640x480.bag", (640, 480)),
    ],
)
def test_every_real_recording_without_flags(tmp_path, real_events_dir, name, geometry):
    """``events frames`` with no --sensor: each real recording on its own sensor's grid."""
    out = frames_cli.main(real_events_dir / name, tmp_path / "f", max_frames=2)
    doc = json.loads((out / "frames.json").read_text())
    f = cv2.imread(str(out / doc["frames"][0]["file"]), cv2.IMREAD_UNCHANGED)
    assert f.shape == geometry[::-1]


@pytest.mark.parametrize("chunk", [7, 1000, 10**6])
def test_streamed_windows_match_the_whole_stream(chunk):
    """window_of / last_window / sliding_windows over chunks of any size give exactly the
    windows of the whole stream (#15: bounded memory for long recordings)."""
    from evpr.events.readers.windows import last_window, sliding_windows, window_of
    from evpr.events.types import EventStream, make_events

    rng = np.random.default_rng(chunk)
    t = np.sort(rng.integers(0, 2_000_000, 20_000))
    ev = make_events(rng.integers(0, 64, t.size), rng.integers(0, 48, t.size), t, t % 2)
    whole = EventStream(ev, 64, 48)
    chunks = lambda: (ev[i : i + chunk] for i in range(0, len(ev), chunk))  # noqa: E731
    got = window_of(chunks(), 500_000, 525_000)
    np.testing.assert_array_equal(got, whole.window(500_000, 525_000).events)
    last, t_last = last_window(chunks(), 25_000)
    assert t_last == int(t[-1])
    np.testing.assert_array_equal(last, whole.window(t_last - 25_000, t_last).events)
    wins = list(sliding_windows(chunks(), 100_000, 25_000))
    assert [e for e, _ in wins] == list(range(int(t[0]) + 25_000, int(t[-1]) + 1, 100_000))
    for end, w in wins:
        np.testing.assert_array_equal(w, whole.window(end - 25_000, end).events)
