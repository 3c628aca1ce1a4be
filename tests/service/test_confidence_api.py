"""``p_correct`` and the fix decision in the API: single bursts, sessions, the threshold's
sources and its bad values, and models exported without a calibrator."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import octet

from evpr.confidence import burst_features
from evpr.confidence.served import Calibration


@pytest.mark.parametrize("rerank", [False, True])
def test_every_answer_carries_p_correct_and_a_fix_decision(client, window, resources, rerank):
    out = client.post("/localize", **octet(window, rerank=rerank)).json()
    p = out["location"]["p_correct"]
    cal = resources.models.calibration.rerank if rerank else resources.models.calibration.retrieval
    assert cal is not None, "the tiny model's re-ranker stage fitted both calibrators"
    assert 0.0 <= p <= 1.0
    assert out["fix_threshold"] == pytest.approx(cal.threshold)
    assert out["fix"] is (p >= cal.threshold)
    assert (out["fix_reason"] is None) is out["fix"]
    assert out["timings_ms"]["calibration"] >= 0


def test_p_correct_is_the_calibrator_of_the_retrieval_shortlist(client, window, resources):
    """The served p_correct is the model's calibrator applied to burst_features of the
    retrieval order: recomputed here from the answer's own shortlist."""
    out = client.post("/localize", **octet(window, rerank=False, top_k=20)).json()
    ll = np.array([[m["lat"], m["lon"]] for m in out["matches"]])
    sq = np.array([m["retrieval_distance"] for m in out["matches"]])
    x = burst_features(ll, sq)
    want = resources.models.calibration.retrieval.predict(x)
    assert out["location"]["p_correct"] == pytest.approx(want, abs=1e-4)


@pytest.mark.parametrize("threshold", [0.0, 1.0])
def test_the_request_threshold_decides(client, window, threshold):
    out = client.post("/localize", **octet(window, fix_threshold=threshold)).json()
    assert out["fix_threshold"] == threshold
    assert out["fix"] is (out["location"]["p_correct"] >= threshold)
    if not out["fix"]:
        assert "below the fix threshold" in out["fix_reason"]
        assert out["matches"], "an answer without a fix still lists its matches"


def test_the_setting_sets_the_default_threshold(make_app, window):
    with TestClient(make_app(fix_threshold=1.0)) as c:
        out = c.post("/localize", **octet(window)).json()
        assert out["fix_threshold"] == 1.0
        over = c.post("/localize", **octet(window, fix_threshold=0.0)).json()
        assert over["fix_threshold"] == 0.0 and over["fix"] is True


@pytest.mark.parametrize("bad", ["1.5", "-0.1", "x"])
def test_bad_thresholds_are_refused(client, window, bad):
    r = client.post("/localize", **octet(window, fix_threshold=bad))
    assert r.status_code == 422 and "fix_threshold" in r.json()["detail"]


def test_a_bad_threshold_setting_is_refused():
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="fix_threshold"):
        Settings(fix_threshold=2.0)


def test_a_session_answer_carries_its_own_p_correct(client, windows):
    for sample, win in windows[:4]:
        out = client.post(
            "/localize", **octet(win, session="conf-1", sequence=3, t_end_us=sample.t_us)
        ).json()
        seq = out["sequence"]
        assert 0.0 <= seq["location"]["p_correct"] <= 1.0, seq
        assert seq["fix"] is (seq["location"]["p_correct"] >= seq["fix_threshold"])
        assert out["location"]["p_correct"] is not None  # the burst's own, beside it


def test_models_without_a_calibrator_still_serve(models_dir, index_dir, window, tmp_path, caplog):
    """An older model.json (no 'calibration'): p_correct null, every answer a fix as before,
    and the reason logged at load and given in the answer."""
    from service.app import create_app
    from service.resources import load_resources
    from service.settings import Settings

    old = tmp_path / "models"
    shutil.copytree(models_dir, old)
    meta = json.loads((old / "model.json").read_text())
    meta.pop("calibration")
    (old / "model.json").write_text(json.dumps(meta))
    with caplog.at_level(logging.WARNING, logger="service.resources"):
        res = load_resources(old, index_dir, ort_threads=1)
    assert any("p_correct off" in r.message for r in caplog.records)
    assert res.models.calibration.reason
    with TestClient(create_app(Settings(ort_threads=1), resources=res)) as c:
        out = c.post("/localize", **octet(window)).json()
    assert out["location"]["p_correct"] is None and out["fix"] is True
    assert "no 'calibration'" in out["fix_reason"]


def test_a_malformed_calibrator_refuses_the_load(models_dir, index_dir, tmp_path):
    from evpr.core.errors import EvprError
    from service.resources import load_resources

    bad = tmp_path / "models"
    shutil.copytree(models_dir, bad)
    meta = json.loads((bad / "model.json").read_text())
    meta["calibration"]["retrieval"]["scale"] = [0.0] * len(
        meta["calibration"]["retrieval"]["scale"]
    )
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(EvprError, match="calibration.retrieval"):
        load_resources(bad, index_dir, ort_threads=1)


def test_reranking_at_other_weights_says_why_it_has_no_p_correct(make_app, window, resources):
    cal = resources.models.calibration.rerank
    fitted = cal.info["policy"]["distance_weight"]
    with TestClient(make_app(rerank_distance_weight=fitted + 1.0)) as c:
        out = c.post("/localize", **octet(window, rerank=True)).json()
    assert out["location"]["p_correct"] is None and out["fix"] is True
    assert "fitted at distance weight" in out["fix_reason"]


def test_calibration_block_parsing():
    assert Calibration.from_block(None).reason
    c = Calibration.from_block({"sequence": {}})
    assert c.reason is None and c.retrieval is None
    cal, why = c.burst(False, 5, 0.0, 0.0)
    assert cal is None and "no retrieval calibrator" in why


def test_a_calibrator_of_other_features_is_not_used(models_dir, index_dir, window, tmp_path):
    """model.json from a version whose calibrator read other features: it loads and serves,
    p_correct null, and the reason names both feature lists."""
    from service.app import create_app
    from service.resources import load_resources
    from service.settings import Settings

    other = tmp_path / "models"
    shutil.copytree(models_dir, other)
    meta = json.loads((other / "model.json").read_text())
    block = meta["calibration"]["retrieval"]
    for key in ("features", "mean", "scale", "coef"):
        block[key] = [*block[key], "log_db_size" if key == "features" else 1.0]
    (other / "model.json").write_text(json.dumps(meta))
    res = load_resources(other, index_dir, ort_threads=1)
    with TestClient(create_app(Settings(ort_threads=1), resources=res)) as c:
        out = c.post("/localize", **octet(window, rerank=False)).json()
    assert out["location"]["p_correct"] is None and out["fix"] is True
    assert "log_db_size" in out["fix_reason"] and "re-export" in out["fix_reason"]
