"""The one end-to-end test: a real ``evpr serve`` (uvicorn on 127.0.0.1) queried over HTTP by
``evpr.client.Localizer`` and ``evpr localize`` with the daytime test windows of the tiny route.

The session's tiny model is trained for 30 steps only and ranks at about chance level (its own
validation says so), so "a correct place" is checked in ways a wrong server cannot pass by
accident, whatever the model's quality:

1. every query's ranking (ids and re-rank probabilities, top K of 40 images, 40 queries) is
   exactly the in-process ModelBundle + IndexStore ranking, an independent re-computation on
   the frame the training pipeline builds (window ending at the sample's time);
2. geometry: every match carries its database image's position, and the location estimate is
   the weighted centroid of the matches within 35 m of the best one (recomputed here), within
   35 m of it;
3. whether a correct place (within 35 m of the query's GPS, the paper's criterion) is among the
   top K is the same over HTTP as in-process, and is reported against a random ranking.
"""

from __future__ import annotations

import json
import math
import signal

import numpy as np
import pytest
from svc_helpers import reference_ranking, served_depth

from evpr.cli import main as evpr_main
from evpr.client import Localizer
from evpr.core.geo import MATCH_RADIUS_M as RADIUS_M
from evpr.core.geo import distance_m
from service.runner import start_server

K = 5
KEY = "e2e-key"


def _chance(n_db: int, n_near: int, k: int) -> float:
    """P(at least one of the n_near correct images among k drawn at random from n_db)."""
    return 0.0 if n_near == 0 else 1.0 - math.comb(n_db - n_near, k) / math.comb(n_db, k)


def test_real_server_answers_correct_places(
    artifacts, windows, resources, tmp_path, monkeypatch, capsys
):
    _, models_dir, index_dir = artifacts
    env = {"EVPR_ORT_THREADS": "1", "EVPR_API_KEY": KEY, "EVPR_DEFAULT_RERANK": "true"}
    server = start_server(index_dir, models_dir, env=env, extra_args=["--workers", "1"])
    with server:
        assert server.url.startswith("http://127.0.0.1:")
        with Localizer(server.url, api_key=KEY, trust_env=False) as loc:
            assert loc.ready()
            results = [loc.localize(w, top_k=K, t_end_us=s.t_us) for s, w in windows]
        # the CLI on a file holding the first query's events
        sample, first = windows[0]
        path = tmp_path / "query.npy"
        np.save(path, first.events)
        monkeypatch.setenv("EVPR_API_KEY", KEY)
        cli = ["localize", str(path), "--url", server.url, "--sensor"]
        cli += [f"{first.width}x{first.height}", "--top-k", str(K), "--at", str(sample.t_us)]
        capsys.readouterr()
        assert evpr_main([*cli, "--json"]) == 0
        cli_json = json.loads(capsys.readouterr().out)
        assert evpr_main(cli) == 0
        table = capsys.readouterr().out
        # SIGTERM: uvicorn finishes, runs the lifespan's shutdown, then re-raises the signal
        assert server.stop() in (0, -signal.SIGTERM), server.log()
        assert "shutting down (0 requests in flight)" in server.log()

    db = resources.index.metadata(np.arange(len(resources.index)))
    pos = {str(m["id"]): (m["lat"], m["lon"]) for m in db}
    db_ll = np.array([(m["lat"], m["lon"]) for m in db])
    hits, ref_hits, chance = 0, 0, 0.0
    for (sample, win), res in zip(windows, results, strict=True):
        ids, scores = reference_ranking(
            resources, win, top_k=K, depth=served_depth(resources), t_end_us=sample.t_us
        )
        assert [m.id for m in res.matches] == ids
        np.testing.assert_allclose([m.rerank_score for m in res.matches], scores, atol=1e-5)
        assert res.window["t_end_us"] == sample.t_us
        lat = np.array([pos[i][0] for i in ids])
        lon = np.array([pos[i][1] for i in ids])
        got = np.array([(m.lat, m.lon) for m in res.matches])
        np.testing.assert_allclose(got, np.stack([lat, lon], axis=1), rtol=0, atol=1e-9)
        near_top = distance_m(lat[0], lon[0], lat, lon) <= RADIUS_M
        w = np.asarray(scores)[near_top]
        if w.sum() > 0:
            assert res.location.lat == pytest.approx(np.average(lat[near_top], weights=w))
            assert res.location.lon == pytest.approx(np.average(lon[near_top], weights=w))
        assert res.location.support == int(near_top.sum())
        assert distance_m(lat[0], lon[0], res.location.lat, res.location.lon) <= RADIUS_M
        d_server = [distance_m(sample.lat, sample.lon, m.lat, m.lon) for m in res.matches]
        d_ref = distance_m(sample.lat, sample.lon, lat, lon)
        hits += bool(min(d_server) <= RADIUS_M)
        ref_hits += bool(d_ref.min() <= RADIUS_M)
        n_near = int(
            (distance_m(sample.lat, sample.lon, db_ll[:, 0], db_ll[:, 1]) <= RADIUS_M).sum()
        )
        assert n_near >= 1  # the query's place is in the database (same traverse, same split)
        chance += _chance(len(db), n_near, K)
    assert hits == ref_hits
    print(
        f"\n{hits}/{len(results)} queries with a correct place in the top {K} over HTTP "
        f"(in-process: {ref_hits}); a random ranking: {chance:.1f}"
    )

    assert [m["id"] for m in cli_json["matches"]] == [m.id for m in results[0].matches]
    assert results[0].matches[0].id in table and "rank" in table and "confidence" in table
