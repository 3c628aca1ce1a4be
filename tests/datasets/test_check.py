"""``evpr dataset check``: a sound dataset passes; each kind of damage is named."""

from __future__ import annotations

import csv
import json

import h5py
import numpy as np
import pytest
from datasets_testutil import make_dataset

from evpr.cli import main as cli_main
from evpr.core.errors import DatasetError
from evpr.datasets.check import check
from evpr.datasets.check import main as check_main
from evpr.datasets.splits import assign_splits, inconsistent_samples, project_to_route


@pytest.fixture()
def ds(tmp_path):
    return make_dataset(tmp_path / "ds")


def _rewrite_csv(path, edit):
    rows = list(csv.DictReader(path.open()))
    edit(rows)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_sound_dataset_passes(ds, capsys):
    rep = check(ds)
    assert rep.ok, rep.problems
    assert rep.n_samples == 120 and rep.n_events == 120 * 200
    assert check_main(ds) == ds.resolve()
    assert cli_main(["dataset", "check", str(ds)]) == 0
    assert "OK" in capsys.readouterr().out


def test_problems_are_named(ds, capsys):
    night = ds / "night"
    (night / "rgb" / "000003.jpg").unlink()

    def damage(rows):
        rows[5]["t_us"], rows[6]["t_us"] = rows[6]["t_us"], rows[5]["t_us"]  # unsorted
        rows[10]["lat"] = "95.0"  # out of range
        rows[20]["t_us"] = str(int(rows[20]["t_us"]) + 200_000)  # window without events
        rows[-1]["split"] = "train"  # a test place put in train in one traverse only

    _rewrite_csv(night / "frames.csv", damage)
    with h5py.File(ds / "daytime" / "events.h5", "r+") as f:
        t = f["t"][:]
        t[100], t[101] = t[101] + 5, t[100]
        f["t"][:] = t
    rep = check(ds)
    text = "\n".join(rep.problems)
    assert "night: missing rgb images" in text and "000003.jpg" in text
    assert "night: sample timestamps unsorted" in text and "row 6" in text
    assert "night: lat/lon out of range" in text and "row 10" in text
    assert "night: samples with no events in their 25 ms window" in text and "row 20" in text
    assert "daytime: event timestamps unsorted in events.h5" in text and "index 101" in text
    assert (
        "night: splits not geographically consistent" in text
        and "row 59: train, neighbours test" in text
    )
    assert "daytime: splits" not in text  # the undamaged traverse is not blamed
    assert len(rep.problems) == 6
    with pytest.raises(DatasetError, match="6 problem"):
        check_main(ds)
    assert cli_main(["dataset", "check", str(ds)]) == 1
    out = capsys.readouterr()
    assert "missing rgb images" in out.out + out.err


def test_structure_problems(tmp_path, ds):
    assert "no such dataset directory" in check(tmp_path / "nope").problems[0]
    (tmp_path / "empty").mkdir()
    assert "dataset.json" in check(tmp_path / "empty").problems[0]
    meta = json.loads((ds / "dataset.json").read_text())
    meta["traverses"].append("sunrise")
    (ds / "dataset.json").write_text(json.dumps(meta))
    (ds / "daytime" / "events.h5").unlink()
    probs = check(ds).problems
    assert any("sunrise: traverse directory" in p for p in probs)
    assert any(p.startswith("daytime: missing") and "events.h5" in p for p in probs)


def test_splits_helpers():
    lat = -27.47 + np.arange(100) * 10 / 111_195.0
    route = np.stack([lat, np.full(100, 153.02)], 1)
    along, off = project_to_route(route + [0, 5e-5], route)  # ~5 m east of the route
    assert np.allclose(along, np.arange(100) * 10, atol=0.1) and np.allclose(off, 4.93, atol=0.1)
    shifted = route[::-1][:80] + [2e-5, 0]  # another traverse, driven backwards, shorter
    labels = assign_splits(
        {"daytime": route, "night": shifted}, fractions={"train": 0.8, "val": 0.1, "test": 0.1}
    )
    assert list(labels["daytime"][[0, 79, 80, 89, 90, 99]]) == [
        "train",
        "train",
        "val",
        "val",
        "test",
        "test",
    ]
    assert (labels["night"][:10] == "test").all() and (labels["night"][-20:] == "train").all()
    assert (
        inconsistent_samples(
            {"a": route, "b": route}, {"a": labels["daytime"], "b": labels["daytime"]}
        )
        == []
    )
    gap = assign_splits({"daytime": route}, gap_m=30)["daytime"]
    assert (gap == "").sum() == 6 and set(gap) == {"", "train", "val", "test"}
