"""Table layout (the paper's Tables II and III), JSON and PNG outputs, on a hand-made result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evpr.learning.evaluation import report as R
from evpr.learning.evaluation import tables as T

NS = [1, 5, 10, 15, 20, 30]
SCEN = ["daytime", "sunset", "night"]


def _method(label, base):
    def block(cols):
        return {
            c: {
                "recall": {str(n): min(1.0, base + 0.01 * i + 0.1 * j) for j, n in enumerate(NS)},
                "chance": {str(n): 0.01 * n for n in NS},
                "n_queries": 40 + i,
                "n_unanswerable": 0,
            }
            for i, c in enumerate(cols)
        }

    return {
        "label": label,
        "scenarios": block(SCEN),
        "traverses": block(["daytime", "sunset1", "sunset2", "night"]),
    }


@pytest.fixture()
def results():
    return {
        "format": "evpr-evaluation/1",
        "protocol": {
            "database_traverse": "daytime",
            "split": "test",
            "radius_m": 35.0,
            "ns": NS,
            "database_size": 123,
            "scenarios": SCEN,
            "traverses": {
                "daytime": "daytime",
                "sunset1": "sunset",
                "sunset2": "sunset",
                "night": "night",
            },
        },
        "rerank_k": 20,
        "rerank_k_selection": {"how": "chosen on val"},
        "chance": {
            "scenarios": {c: {str(n): 0.01 * n for n in NS} for c in SCEN},
            "traverses": {
                c: {str(n): 0.01 * n for n in NS}
                for c in ["daytime", "sunset1", "sunset2", "night"]
            },
        },
        "methods": {
            "rgb": _method("RGB (camera)", 0.5),
            "events": _method("Event (DAVIS)", 0.3),
            "retrieval": _method("Ours (retrieval)", 0.1),
            "hybrid": _method("Ours (hybrid)", 0.2),
        },
    }


def _rows(md):
    return [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()]


def test_table_ii_layout(results):
    rows = _rows(T.table_ii(results))
    assert rows[0] == ["Methods", "N", *SCEN]
    body = rows[2:]
    # methods x N rows (aps absent: skipped), then 6 chance rows, then the query counts
    assert len(body) == 3 * len(NS) + len(NS) + 1
    assert [r[0] for r in body[:: len(NS)][:4]] == [
        "RGB (camera)",
        "Event (DAVIS)",
        "Ours (hybrid)",
        "Chance",
    ]
    assert [r[1] for r in body[: len(NS)]] == [str(n) for n in NS]
    # rgb is best everywhere: bold; its Recall@1 at daytime is 0.50
    assert body[0][2] == "**0.50**"
    assert body[len(NS)][2] == "0.30"  # events, N=1, daytime, not bold
    assert body[3 * len(NS)][2] == "0.01"  # chance N=1
    assert body[-1] == ["*queries*", "", "40", "41", "42"]


def test_table_iii_has_retrieval_and_hybrid(results):
    rows = _rows(T.table_iii(results))
    labels = [r[0] for r in rows[2:] if r[0]]
    assert labels == ["Ours (retrieval)", "Ours (hybrid)", "Chance", "*queries*"]
    assert rows[2][2] == "0.10" and rows[2 + len(NS)][2] == "**0.20**"


def test_per_traverse_table_shows_both_sunsets(results):
    rows = _rows(T.per_traverse_table(results))
    assert rows[0][2:] == ["daytime", "sunset1", "sunset2", "night"]


def test_missing_value_and_nan(results):
    results["methods"]["hybrid"]["scenarios"]["night"]["recall"]["1"] = float("nan")
    del results["methods"]["retrieval"]["scenarios"]["night"]
    rows = _rows(T.table_iii(results))
    assert rows[2][4] == "-" and rows[2 + len(NS)][4] == "-"


def test_report_json_and_png_written(results, tmp_path):
    md = R.markdown_report(results)
    assert "sunset = sunset1 + sunset2" in md and "K = 20" in md
    assert "### Table II" in md and "### Table III" in md
    j = R.write_json(results, tmp_path / "results.json")
    assert json.loads(j.read_text())["methods"]["hybrid"]["scenarios"]["night"]["recall"][
        "30"
    ] == pytest.approx(0.72)
    m = R.write_markdown(results, tmp_path / "tables.md")
    assert m.read_text().startswith("Database: the `test` split of `daytime` (123 samples)")
    png = R.plot_curves(results, tmp_path / "curves.png")
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 600
    assert float(np.std(img)) > 5  # something was drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.png", "results.json", "tables.md"]


def test_error_table(results):
    assert T.error_table(results) is None  # results from before the error profile
    assert "first answers are wrong" not in R.markdown_report(results)
    trav = results["methods"]["retrieval"]["traverses"]
    for i, c in enumerate(trav):
        trav[c].update(errors=3 + i, error_m=150.0 + i if i else float("nan"))
    rows = _rows(T.error_table(results))
    assert rows[0] == ["Methods", "daytime", "sunset1", "sunset2", "night"]
    assert rows[2] == ["Ours (retrieval)", "3", "4 @ 151 m", "5 @ 152 m", "6 @ 153 m"]
    assert len(rows) == 3  # only the methods that have the fields
    assert "### Where the first answers are wrong" in R.markdown_report(results)
