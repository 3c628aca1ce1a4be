"""The service imports, loads the tiny index and answers with torch impossible to import.

This is what the Docker image runs (a ``pip install .[serve]`` environment has no torch)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from svc_helpers import reference_ranking, served_depth

from evpr.events.types import EVENT_DTYPE

REPO = Path(__file__).resolve().parents[2]

CODE = """
import json, sys
sys.modules["torch"] = None  # any 'import torch' now raises ImportError
import numpy as np
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import Settings

models, index, events, w, h = sys.argv[1:6]
# re-rank whatever the tiny model's val recommended (as the conftest's clients do)
app = create_app(
    Settings(models_dir=models, index_dir=index, ort_threads=1, default_rerank=True)
)
with TestClient(app) as c:
    ready = c.get("/readyz")
    r = c.post(
        "/localize",
        content=open(events, "rb").read(),
        params={"width": w, "height": h, "top_k": 3},
        headers={"content-type": "application/octet-stream"},
    )
heavy = sorted(
    m for m in sys.modules
    if m.split(".")[0] in ("torch", "model_export") or m.startswith(("evpr.learning.model", "evpr.learning.training"))
)
print(json.dumps({
    "ready": ready.status_code, "status": r.status_code, "body": r.json(),
    "torch": sys.modules["torch"] is None, "heavy": [m for m in heavy if m != "torch"],
}))
"""


def test_serves_with_torch_blocked(models_dir, index_dir, window, resources, tmp_path):
    events = tmp_path / "events.bin"
    events.write_bytes(np.ascontiguousarray(window.events, EVENT_DTYPE).tobytes())
    args = [str(models_dir), str(index_dir), str(events), str(window.width), str(window.height)]
    proc = subprocess.run(
        [sys.executable, "-c", CODE, *args], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["ready"] == 200
    assert out["status"] == 200, out["body"]
    assert out["torch"] is True and out["heavy"] == []
    ids, _ = reference_ranking(resources, window, top_k=3, depth=served_depth(resources))
    assert [m["id"] for m in out["body"]["matches"]] == ids
