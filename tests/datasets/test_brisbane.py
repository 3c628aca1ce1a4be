"""The Brisbane-Event-VPR importer on small files in exactly the release's layout.

Bags written with rosbags (``dvs_msgs/EventArray`` on ``/dvs/events``, ``sensor_msgs/Image`` on
``/dvs/image_raw``), NMEA logs with GGA / RMC sentences, a consumer video written with
``cv2.VideoWriter`` and a parquet event file.
"""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evpr.cli import main as cli_main
from evpr.core.errors import DatasetError
from evpr.datasets.brisbane import TRAVERSES, main
from evpr.datasets.brisbane_frames import nearest_frames
from evpr.datasets.check import check
from evpr.datasets.format import Dataset
from evpr.datasets.nmea import parse_line, read_nmea

W, H = 346, 260
LAT0, LON0 = -27.4700, 153.0200
M_LAT = 111_195.0  # metres per degree of latitude (mean sphere)
NIGHT_VB = 1_600_000_000.0
FRACTIONS = {"train": 0.6, "val": 0.2, "test": 0.2}
EVENT_GAP = (13.5, 14.5)  # s after GPS time 0 without events (daytime)

DVS_EVENT = "uint16 x\nuint16 y\ntime ts\nbool polarity\n"
DVS_EVENT_ARRAY = "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"


def _typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    types.update(get_types_from_msg(DVS_EVENT, "dvs_msgs/msg/Event"))
    types.update(get_types_from_msg(DVS_EVENT_ARRAY, "dvs_msgs/msg/EventArray"))
    ts.register(types)
    return ts


def _nmea_line(body: str) -> str:
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    return f"${body}*{cs:02X}"


def _ddmm(v: float, deg: int) -> str:
    a = abs(v)
    return f"{int(a):0{deg}d}{(a - int(a)) * 60:08.5f}"


def write_nmea(path, lon0: float) -> None:
    """GPS time 0 at 08:04:59 (a sentence without fix); fixes at 1 Hz from 08:05:00, 10 m/s north."""
    lines = [
        _nmea_line("GPGGA,080459.00,,,,,0,00,99.9,,,,,,"),
        "garbage line",
        "$GPGGA,080459.50,bad*00",
    ]
    for f in range(21):
        lat = LAT0 + 10 * f / M_LAT
        hhmmss = f"0805{f:02d}.00"
        la, lo = _ddmm(lat, 2), _ddmm(lon0, 3)
        lines.append(_nmea_line(f"GPGGA,{hhmmss},{la},S,{lo},E,1,08,0.9,10.0,M,0.0,M,,"))
        lines.append(
            _nmea_line(f"GPRMC,{hhmmss},A,{la},S,{lo},E,19.4,0.0,240420,,,A")
        )  # same fix: a repeat
        if f == 5:
            lines.append(
                _nmea_line(f"GPGGA,0805{f:02d}.50,0000.0000,N,00000.0000,E,1,08,0.9,,,,,,")
            )  # lat 0
    path.write_text("\r\n".join(lines) + "\r\n")


def gps_t(i_m: float) -> float:
    """GPS seconds at ``i_m`` metres along the route (first fix at 1 s, 10 m/s)."""
    return 1.0 + i_m / 10.0


def event_times_us(vb: float, gap=None) -> np.ndarray:
    rel = np.arange(-1.0, 21.0, 0.005)
    if gap is not None:
        rel = rel[(rel <= gap[0]) | (rel >= gap[1])]
    return np.round((vb + rel) * 1e6).astype(np.int64)


def write_bag(path, vb: float, with_events: bool) -> dict:
    from rosbags.rosbag1 import Writer

    ts = _typestore()
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Event, EventArray = ts.types["dvs_msgs/msg/Event"], ts.types["dvs_msgs/msg/EventArray"]
    Image = ts.types["sensor_msgs/msg/Image"]

    def stamp(t_us):
        return Time(sec=int(t_us // 1_000_000), nanosec=int(t_us % 1_000_000) * 1000)

    msgs = []  # (record time ns, topic, message)
    t_ev = event_times_us(vb, EVENT_GAP)
    k = np.arange(len(t_ev))
    xs, ys, ps = k % W, (k * 7) % H, k % 2
    if with_events:
        for lo in range(0, len(t_ev), 20):
            evs = [
                Event(x=int(xs[j]), y=int(ys[j]), ts=stamp(int(t_ev[j])), polarity=bool(ps[j]))
                for j in range(lo, min(lo + 20, len(t_ev)))
            ]
            t_last = int(t_ev[min(lo + 20, len(t_ev)) - 1])
            hdr = Header(seq=lo, stamp=stamp(t_last), frame_id="")
            msgs.append(
                (
                    t_last * 1000,
                    "/dvs/events",
                    EventArray(header=hdr, height=H, width=W, events=evs),
                )
            )
    aps_t = []
    for j in range(84):  # 4 Hz, 80 ms after each quarter second
        t_us = round((vb + 0.25 * j + 0.08) * 1e6)
        img = np.full((H, W), j, np.uint8)
        msgs.append((t_us * 1000, "/dvs/image_raw", _image(Image, Header, stamp(t_us), img)))
        aps_t.append(t_us)
    for t_rel, shape, secs in ((gps_t(49.0), (100, 100), None), (gps_t(70.0), (H, W), 50)):
        t_us = round((vb + t_rel) * 1e6)  # exactly at a sample time: chosen if not dropped
        st = stamp(t_us) if secs is None else Time(sec=secs, nanosec=0)
        msgs.append(
            (
                t_us * 1000,
                "/dvs/image_raw",
                _image(Image, Header, st, np.full(shape, 255, np.uint8)),
            )
        )
    msgs.sort(key=lambda m: m[0])
    with Writer(path) as w:
        conns = {}
        for topic, typ in (
            ("/dvs/events", "dvs_msgs/msg/EventArray"),
            ("/dvs/image_raw", "sensor_msgs/msg/Image"),
        ):
            conns[topic] = w.add_connection(topic, typ, typestore=ts)
        for t_ns, topic, msg in msgs:
            w.write(conns[topic], t_ns, ts.serialize_ros1(msg, conns[topic].msgtype))
    return {"events": (t_ev, xs, ys, ps), "aps_t": np.array(aps_t)}


def _image(Image, Header, st, img):
    h, w = img.shape
    return Image(
        header=Header(seq=0, stamp=st, frame_id=""),
        height=h,
        width=w,
        encoding="mono8",
        is_bigendian=0,
        step=w,
        data=img.reshape(-1),
    )


def write_video(path, n_frames: int = 72, fps: float = 4.0) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    assert vw.isOpened()
    for k in range(n_frames):
        vw.write(np.full((480, 640, 3), 3 * k, np.uint8))
    vw.release()


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("brisbane")
    for d in ("bags", "nmea", "videos", "parquet"):
        (root / d).mkdir()
    day, night = TRAVERSES["daytime"], TRAVERSES["night"]
    truth = write_bag(root / "bags" / f"{day.bag}.bag", day.video_beginning, with_events=True)
    truth_n = write_bag(root / "bags" / f"{night.bag}.bag", NIGHT_VB, with_events=False)
    write_nmea(root / "nmea" / f"{day.stem}.nmea", LON0)
    write_nmea(root / "nmea" / f"{night.stem}.nmea", LON0 + 3 / (M_LAT * np.cos(np.radians(LAT0))))
    write_video(root / "videos" / f"{day.stem}.avi")
    t = event_times_us(NIGHT_VB)
    k = np.arange(len(t))
    table = pa.table(
        {
            "t": t.astype(np.uint64),
            "x": (k % W).astype(np.int16),
            "y": (k % H).astype(np.int16),
            "p": (k % 2).astype(np.int8),
        }
    )
    pq.write_table(
        table,
        root / "parquet" / f"{night.bag}_no_hot_pixels_nobursts_denoised.parquet",
        row_group_size=1000,
    )
    return root, truth, truth_n


def test_nmea(release):
    root = release[0]
    fixes = read_nmea(root / "nmea" / f"{TRAVERSES['daytime'].stem}.nmea")
    assert fixes.shape == (21, 3)  # the lat-0 fix and the RMC repeats are dropped
    assert np.allclose(fixes[:, 0], np.arange(21) + 1.0)  # time 0 = first time-stamped sentence
    assert np.allclose(fixes[:, 1], LAT0 + 10 * np.arange(21) / M_LAT, atol=2e-6)
    assert np.allclose(fixes[:, 2], LON0, atol=2e-6)
    good = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert parse_line(_nmea_line(good))[1:] == pytest.approx((48.1173, 11.516667), abs=1e-5)
    assert parse_line(_nmea_line(good)[:-2] + "00") is None  # bad checksum
    (root / "empty.nmea").write_text(_nmea_line("GPGSV,3,1,11") + "\n")
    with pytest.raises(DatasetError, match="no GPS fix"):
        read_nmea(root / "empty.nmea")


def test_nearest_frames():
    frames = [(100, "a"), (200, "b"), (1000, "c")]
    got = list(
        nearest_frames(np.array([0, 140, 160, 600, 700, 5000]), iter(frames), max_gap_us=450)
    )
    assert got == ["a", "a", "b", "b", "c", None]
    assert list(nearest_frames(np.array([600]), iter(frames), max_gap_us=350)) == [None]


def test_import(release, tmp_path):
    root, truth, truth_n = release
    out = main(
        bags=root / "bags",
        nmea=root / "nmea",
        videos=root / "videos",
        parquet=root / "parquet",
        out=tmp_path / "bris",
        spacing_m=7.0,
        video_beginning={"night": NIGHT_VB},
        fractions=FRACTIONS,
    )
    ds = Dataset.open(out)
    assert ds.traverses == ["daytime", "night"] and ds.sensor == (W, H)
    assert ds.meta["provenance"]["synthetic"] is False
    assert ds.meta["provenance"]["video_beginning"]["night"] == NIGHT_VB

    # daytime: a sample every 7 m while the video lasts (18 s), except in the event gap
    vb = TRAVERSES["daytime"].video_beginning
    idx = [i for i in range(25) if i not in (18, 19)]
    s = ds.samples("daytime")
    assert [x.index for x in s] == list(range(len(idx)))
    t_exp = np.array([(vb + gps_t(7.0 * i)) * 1e6 for i in idx])
    assert np.abs(np.array([x.t_us for x in s]) - t_exp).max() < 3000  # NMEA quantisation: 2 cm
    assert np.allclose([x.lat for x in s], [LAT0 + 7.0 * i / M_LAT for i in idx], atol=5e-6)
    assert np.allclose([x.lon for x in s], LON0, atol=5e-6)
    assert [x.split for x in s] == ["train"] * 15 + ["val"] * 3 + ["test"] * 5
    aps_rel = np.arange(84) * 0.25 + 0.08
    for x, i in zip(s, idx, strict=True):
        rgb = cv2.imread(str(x.rgb))
        assert rgb.shape == (H, W, 3)  # resized from 640x480 as the paper does
        assert abs(rgb.mean() - 3 * round(4 * gps_t(7.0 * i))) < 3  # the video frame at t - vb
        aps = cv2.imread(str(x.aps), cv2.IMREAD_UNCHANGED)
        assert aps.shape == (H, W)
        assert aps[0, 0] == np.abs(aps_rel - gps_t(7.0 * i)).argmin()  # nearest valid APS frame

    ar = ds.events("daytime")
    t_ev, xs, ys, ps = truth["events"]
    ev = ar.window(0, 2**62)
    assert len(ar) == len(t_ev) and np.array_equal(ev["t"], t_ev)
    assert (
        np.array_equal(ev["x"], xs) and np.array_equal(ev["y"], ys) and np.array_equal(ev["p"], ps)
    )

    # night: events from parquet, no video, offset overridden, placed on the daytime route
    n = ds.samples("night")
    assert len(n) == 29 and all(x.rgb is None and x.aps is not None for x in n)
    assert abs(n[0].t_us - (NIGHT_VB + gps_t(0)) * 1e6) <= 1
    assert [x.split for x in n] == ["train"] * 15 + ["val"] * 5 + ["test"] * 9
    assert len(ds.events("night")) == len(event_times_us(NIGHT_VB))
    rep = check(out)
    assert rep.ok, rep.problems


def test_cli_and_errors(release, tmp_path, capsys):
    root = release[0]
    args = [
        "dataset",
        "import-brisbane",
        "--bags",
        str(root / "bags"),
        "--nmea",
        str(root / "nmea"),
    ]
    out = tmp_path / "cli"
    assert (
        cli_main(
            [
                *args,
                "--out",
                str(out),
                "--traverses",
                "daytime",
                "--spacing-m",
                "20",
                "--video-beginning",
                "daytime=1587705130.80",
            ]
        )
        == 0
    )
    ds = Dataset.open(out)
    assert ds.traverses == ["daytime"] and len(ds.samples("daytime")) == 11  # 0..200 m
    assert ds.samples("daytime")[0].rgb is None
    assert cli_main([*args, "--out", str(tmp_path / "x"), "--video-beginning", "dusk=1"]) == 2
    assert "unknown Brisbane traverse 'dusk'" in capsys.readouterr().err
    assert cli_main([*args, "--out", str(tmp_path / "x"), "--traverses", "sunrise"]) == 2
    assert "sunrise" in capsys.readouterr().err
    for flag, value, words in (
        ("--spacing-m", "0", "--spacing-m must be > 0"),  # 0 once meant the default silently
        ("--spacing-m", "-3", "--spacing-m must be > 0"),
        ("--split-gap-m", "-1", "--split-gap-m must be >= 0"),
        ("--rgb-size", "0x10", "--rgb-size"),
        ("--rgb-size", "640x", "invalid --rgb-size '640x'"),
        ("--rgb-size", "640x480x3", "expected WIDTHxHEIGHT"),
    ):
        assert cli_main([*args, "--out", str(tmp_path / "x"), flag, value]) == 2
        assert words in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
