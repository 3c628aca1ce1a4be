"""The web viewer end to end in a real browser: Debian's Chromium driven by Playwright against a
real ``evpr serve`` on the tiny artifacts. Screenshots go to ``test-artifacts/`` (not in git).

Skips (with the reason) only where Playwright or a Chromium binary is missing; ``.ci/run``
installs Chromium with apt-get.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"
SPARKLERS = "evt2_sparklers_gen3_640x480.raw"


def _chromium() -> str | None:
    for name in (os.environ.get("EVPR_CHROMIUM"), "chromium", "chromium-browser"):
        if name and (path := shutil.which(name)):
            return path
    return None


playwright = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed")
CHROMIUM = _chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium binary (apt-get install chromium)"
)


@pytest.fixture(scope="module")
def server(artifacts, tmp_path_factory):
    from service.runner import start_server

    dataset, models, index = artifacts
    results = tmp_path_factory.mktemp("results") / "results.json"
    methods = {
        "retrieval": {
            "label": "Ours (retrieval)",
            "scenarios": {"daytime": {"recall": {"1": 0.5, "5": 0.8}, "n_queries": 10}},
        }
    }
    results.write_text(
        json.dumps(
            {
                "format": "evpr-evaluation/1",
                "dataset": {"name": "tiny"},
                "protocol": {"ns": [1, 5], "scenarios": ["daytime"], "database_size": 10},
                "methods": methods,
                "confidence": {
                    "methods": {
                        "served": {
                            "threshold": 0.9,
                            "scenarios": {
                                "daytime": {
                                    "queries": 10,
                                    "pr_auc": 0.812,
                                    "recall_at_p99": 0.4,
                                    "recall_at_p100": 0.3,
                                    "ece": 0.05,
                                    "brier": 0.1,
                                    "auroc_with_off_map": 0.93,
                                    "off_map": {"queries": 8, "fixes": 1, "false_fixes": 1},
                                }
                            },
                        }
                    }
                },
            }
        )
    )
    extra = ["--dataset", str(dataset), "--results", str(results), "--ort-threads", "1"]
    with start_server(index, models, extra_args=extra, timeout_s=120) as srv:
        yield srv


@pytest.fixture
def page(server):
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 1400, "height": 1000})
        pg.console_errors = []
        pg.on("console", lambda m: m.type == "error" and pg.console_errors.append(m.text))
        pg.on("pageerror", lambda e: pg.console_errors.append(str(e)))
        yield pg
        browser.close()


def _shot(page, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / name), full_page=True)


def _loaded_images(page, selector: str) -> list[int]:
    return page.eval_on_selector_all(
        selector, "els => els.map(e => e.complete ? e.naturalWidth : 0)"
    )


def test_page_loads_without_console_errors(page, server) -> None:
    page.goto(server.url + "/")  # redirected to /ui
    page.wait_for_selector("body[data-state=ready]", timeout=20_000)
    assert page.url.endswith("/ui")
    assert "ready" in page.inner_text("#status")
    assert page.console_errors == []


def test_dropping_a_real_recording_shows_a_frame_and_matches(page, server, real_events_dir) -> None:
    page.goto(server.url + "/ui")
    page.wait_for_selector("body[data-state=ready]", timeout=20_000)
    data = base64.b64encode((real_events_dir / SPARKLERS).read_bytes()).decode()
    dt = page.evaluate_handle(
        """([b64, name]) => {
            const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
            const dt = new DataTransfer();
            dt.items.add(new File([bytes], name));
            return dt;
        }""",
        [data, SPARKLERS],
    )
    page.dispatch_event("#drop", "drop", {"dataTransfer": dt})
    page.wait_for_selector("body[data-state=result]", timeout=30_000)
    assert "521252 events" in page.inner_text("#rec-info")
    page.wait_for_function(
        "[...document.querySelectorAll('#matches img')].every(i => i.complete && i.naturalWidth > 0)",
        timeout=20_000,
    )
    assert page.eval_on_selector("#frame", "e => e.naturalWidth") > 0
    thumbs = _loaded_images(page, "#matches img")
    assert len(thumbs) == 10 and all(w > 0 for w in thumbs)
    assert "confidence" in page.inner_text("#estimate")
    assert "p_correct" in page.inner_text("#estimate")
    # the fix decision, plainly: "fix" or "NO FIX" (a real recording far from the tiny map)
    assert page.inner_text("#fix") in ("fix", "NO FIX")
    assert page.get_attribute("#fix", "data-fix") in ("true", "false")
    _shot(page, "viewer-recording.png")
    assert page.console_errors == []


def test_a_dataset_sample_shows_estimate_and_ground_truth(page, server) -> None:
    page.goto(server.url + "/ui")
    page.wait_for_selector("body[data-state=ready]", timeout=20_000)
    page.select_option("#sample", index=1)
    page.wait_for_selector("body[data-state=result]", timeout=30_000)
    text = page.inner_text("#estimate")
    assert "ground truth" in text and "error" in text
    err = float(page.get_attribute("#estimate", "data-error-m"))
    assert err >= 0
    # the map drew the ground truth (green) and the estimate (red)
    colours = page.evaluate(
        """() => {
            const c = document.getElementById('map'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let g = 0, r = 0;
            for (let i = 0; i < d.length; i += 4) {
                if (d[i] === 0x1a && d[i + 1] === 0x8f && d[i + 2] === 0x3a) g++;
                if (d[i] === 0xc8 && d[i + 1] === 0x1e && d[i + 2] === 0x1e) r++;
            }
            return [g, r];
        }"""
    )
    assert colours[0] > 0 and colours[1] > 0
    page.wait_for_function(
        "[...document.querySelectorAll('#matches img')].every(i => i.complete && i.naturalWidth > 0)",
        timeout=20_000,
    )
    _shot(page, "viewer-sample.png")
    assert page.console_errors == []


def test_results_page_draws_curves_and_table(page, server) -> None:
    page.goto(server.url + "/ui/results")
    page.wait_for_selector("body[data-state=result]", timeout=20_000)
    assert page.locator("canvas[data-scenario=daytime]").count() == 1
    assert "0.500" in page.inner_text("#table")
    conf = page.inner_text("#confidence")  # the confidence block: p_correct's metrics
    assert "0.812" in conf and "1/8 (1)" in conf
    _shot(page, "viewer-results.png")
    assert page.console_errors == []


def test_a_recording_played_as_a_track_and_its_session_followed(page, server, real_events_dir):
    """The uploaded recording localised every 25 ms in one session: each answer's sequence
    estimate joins the trail; then the viewer follows that live session through /sessions."""
    page.goto(server.url + "/ui")
    page.wait_for_selector("body[data-state=ready]", timeout=20_000)
    page.set_input_files("#file", str(real_events_dir / SPARKLERS))
    page.wait_for_selector("body[data-state=result]", timeout=30_000)
    page.click("#play")
    page.wait_for_selector("body[data-state=track-done]", timeout=60_000)
    n = int(page.get_attribute("body", "data-trail"))
    assert n == 3  # 95.9 ms of events, windows of 25 ms every 25 ms
    assert "sequence estimate" in page.inner_text("#status")
    page.click("#refresh-sessions")
    page.wait_for_function("document.getElementById('session').value.startsWith('viewer-')")
    page.click("#follow")
    page.wait_for_function("document.body.dataset.follow === '3'", timeout=10_000)
    assert "3 queries" in page.inner_text("#follow-status")
    _shot(page, "viewer-track.png")
    assert page.console_errors == []
