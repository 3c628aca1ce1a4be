"""``evpr dataset preview``: layout and content of the preview image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from datasets_testutil import H, W, make_dataset

from evpr.cli import main as cli_main
from evpr.core.errors import DatasetError
from evpr.datasets.format import Dataset
from evpr.datasets.preview import main as preview_main
from evpr.datasets.preview import render


def test_preview(tmp_path):
    root = make_dataset(tmp_path / "ds", n=40)
    ds = Dataset.open(root)
    img = render(ds, places=3, tile_width=120)
    th = round(120 * H / W)
    assert img.shape == (28 + 3 * 3 * th, 110 + 2 * 120, 3)
    anchors = np.linspace(0, 39, 5)[1:-1].round().astype(int)
    for r, i in enumerate(anchors):
        y = 28 + r * 3 * th
        rgb = img[y + 5 : y + th - 5, 110 + 5 : 110 + 115]
        assert abs(float(rgb.mean()) - (i * 4) % 256) < 2  # the place's own image
        ev = img[y + 2 * th + 2 : y + 3 * th - 2, 110 + 2 : 110 + 118]
        assert ev.std() > 5  # an event frame, not a blank tile
    out = preview_main(root, tmp_path / "p" / "preview.png", places=2)
    assert cv2.imread(str(out)).shape[0] == 28 + 2 * 3 * round(240 * H / W)
    assert not list((tmp_path / "p").glob(".*tmp*"))
    assert (
        cli_main(
            ["dataset", "preview", str(root), "--out", str(tmp_path / "c.png"), "--places", "1"]
        )
        == 0
    )
    assert (tmp_path / "c.png").is_file()
    with pytest.raises(DatasetError, match="sunrise"):
        render(ds, traverses=["sunrise"])
    for n in (0, -2):  # no silent one-place preview
        with pytest.raises(DatasetError, match="--places"):
            preview_main(root, tmp_path / "bad.png", places=n)
    assert not (tmp_path / "bad.png").exists()
