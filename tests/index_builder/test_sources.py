"""Database image sources: the CSV parser and the dataset traverse."""

from __future__ import annotations

from pathlib import Path

import pytest
from index_testutil import small_dataset, write_csv

from index_builder.sources import (
    BadImageError,
    ImageRecord,
    SourceError,
    csv_records,
    dataset_records,
    fingerprint,
    read_image,
)


def test_csv_columns_and_relative_paths(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "db.csv"
    p.write_text(
        "Path, lat ,lon,id,timestamp\n"
        "a.png,-27.5,153.0,first,1700000000\n"
        "/abs/b.jpg,10,20,,2024-01-02T03:04:05\n"
        "\n"
        "../c.png,0,0,third,12.5\n"
    )
    recs = csv_records(p)
    assert [r.id for r in recs] == ["first", "/abs/b.jpg", "third"]  # id defaults to the path
    assert recs[0].path == tmp_path / "sub" / "a.png"
    assert recs[1].path == Path("/abs/b.jpg")
    assert recs[2].path == tmp_path / "sub" / ".." / "c.png"
    assert (recs[0].lat, recs[0].lon) == (-27.5, 153.0)
    assert [r.timestamp for r in recs] == [1700000000, "2024-01-02T03:04:05", 12.5]


def test_csv_without_optional_columns(tmp_path):
    p = write_csv(
        tmp_path / "db.csv", [{"path": "x.png", "lat": 1, "lon": 2}], ("path", "lat", "lon")
    )
    (r,) = csv_records(p)
    assert r == ImageRecord("x.png", tmp_path / "x.png", 1.0, 2.0, None)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty file"),
        ("path,lat\nx.png,1\n", "missing column.*lon"),
        ("path,lat,lon\n", "no image rows"),
        ("path,lat,lon\nx.png,north,2\n", r"line 2: lat 'north' is not a number"),
        ("path,lat,lon\nx.png,1,2\ny.png,1,190\n", r"line 3: lon 190.0 is outside"),
        ("path,lat,lon\n,1,2\n", "line 2: empty path"),
        ("path,lat,lon,id\na.png,1,2,k\nb.png,1,2,k\n", "line 3: id 'k' already used on line 2"),
    ],
)
def test_csv_errors_name_line_and_value(tmp_path, text, match):
    p = tmp_path / "db.csv"
    p.write_text(text)
    with pytest.raises(SourceError, match=match):
        csv_records(p)


def test_csv_missing_file(tmp_path):
    with pytest.raises(SourceError, match="cannot open the images CSV"):
        csv_records(tmp_path / "none.csv")


def test_read_image_reasons(tmp_path):
    with pytest.raises(BadImageError, match="missing"):
        read_image(ImageRecord("a", tmp_path / "a.png", 0, 0))
    (tmp_path / "b.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(BadImageError, match="not a decodable image"):
        read_image(ImageRecord("b", tmp_path / "b.png", 0, 0))
    with pytest.raises(BadImageError, match="no image of this kind"):
        read_image(ImageRecord("c", None, 0, 0))


def test_fingerprint_changes_with_content():
    a = [ImageRecord("a", Path("/a.png"), 1.0, 2.0, None)]
    b = [ImageRecord("a", Path("/a.png"), 1.0, 2.5, None)]
    assert fingerprint(a) == fingerprint(list(a)) != fingerprint(b)


def test_dataset_records(tmp_path):
    root = small_dataset(tmp_path / "ds")
    recs = dataset_records(root, "daytime", "test", "aps")
    assert [r.id for r in recs] == [f"daytime/{i:06d}" for i in range(1, 12, 2)]
    assert all(r.path.is_file() and "aps" in r.path.parts[-2] for r in recs)
    assert recs[0].timestamp == 2000 and recs[0].lat == pytest.approx(-27 + 1e-4)
    assert len(dataset_records(root, "night", None, "rgb")) == 12
    assert read_image(recs[0]).shape == (30, 40, 3)  # a gray APS frame comes as 3 channels
    with pytest.raises(SourceError, match="--images"):
        dataset_records(root, "daytime", "test", "depth")
    with pytest.raises(Exception, match="no traverse 'dusk'"):
        dataset_records(root, "dusk", "test", "rgb")


def test_csv_route_order(tmp_path):
    """route/position columns: positions default to the row order within each route."""
    p = tmp_path / "db.csv"
    p.write_text(
        "path,lat,lon,route,position\n"
        "a.png,1,2,north,\n"
        "b.png,1,2,south,7.5\n"
        "c.png,1,2,north,\n"
        "d.png,1,2,,\n"
    )
    recs = csv_records(p)
    assert [(r.route, r.position) for r in recs] == [
        ("north", 0.0),
        ("south", 7.5),
        ("north", 1.0),
        (None, None),
    ]
    p.write_text("path,lat,lon,position\na.png,1,2,3\n")
    with pytest.raises(SourceError, match="line 2: a position needs a route"):
        csv_records(p)
    p.write_text("path,lat,lon,route,position\na.png,1,2,r,first\n")
    with pytest.raises(SourceError, match="line 2: position 'first' is not a number"):
        csv_records(p)
    # records without a route keep the fingerprint they had before route order existed
    plain = [ImageRecord("a", Path("/a.png"), 1.0, 2.0, None)]
    routed = [ImageRecord("a", Path("/a.png"), 1.0, 2.0, None, "r", 0.0)]
    assert fingerprint(plain) != fingerprint(routed)


def test_dataset_records_carry_the_traverse_order(tmp_path):
    recs = dataset_records(small_dataset(tmp_path / "ds"), "daytime", "all")
    assert {r.route for r in recs} == {"daytime"}
    assert [r.position for r in recs] == sorted(r.position for r in recs)
