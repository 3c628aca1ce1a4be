"""The web viewer's pages (router): ``GET /`` redirects to ``/ui``; ``/ui`` is the query page,
``/ui/results`` the evaluation page, ``/ui/static/*`` their files (``service/static``: plain
JS and CSS, no build step, nothing fetched from elsewhere), ``GET /results.json`` the
``results.json`` of ``--results FILE``. The pages are open; what they fetch (``/localize``,
``/images``, ``/recordings``, ``/samples``, ``/map``) needs the API key when one is set: the
page asks for it and keeps it in the tab's session storage.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from service.deps import AuthDep, SettingsDep
from service.schemas import ErrorOut

STATIC = Path(__file__).with_name("static")

router = APIRouter(tags=["viewer"], responses={s: {"model": ErrorOut} for s in (401, 404, 422)})
static_files = StaticFiles(directory=STATIC)


@router.get("/", include_in_schema=False)
def root() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=307)


@router.get("/ui", include_in_schema=False)
def ui() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/ui/results", include_in_schema=False)
def ui_results() -> FileResponse:
    return FileResponse(STATIC / "results.html", media_type="text/html")


@router.get("/results.json", dependencies=[AuthDep])
def results(s: SettingsDep) -> JSONResponse:
    """The evaluation results the service was started with (``--results FILE``)."""
    if s.results_file is None:
        raise HTTPException(404, "no results: start the service with --results results.json")
    try:
        data = json.loads(Path(s.results_file).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HTTPException(404, f"cannot read {s.results_file}: {exc}") from None
    return JSONResponse(data, headers={"Cache-Control": "no-store"})
