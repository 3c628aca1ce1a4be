"""Database images and positions for the web viewer (router).

``GET /images/{id}?size=N`` serves a thumbnail (JPEG, longest side ``N`` px, 16..2048, default
256) of an image **listed in the index**: the id is looked up in the index's metadata and only
the path stored there is opened, so no request names a file (``../``, absolute paths and ids
the index does not list are 404). Answers carry an ``ETag`` and ``Cache-Control``; a matching
``If-None-Match`` gets 304. ``GET /map/points`` gives the index's positions for the map
(every row, or an even subsample of at most ``limit``). Both sit behind the API key when one
is set.
"""

from __future__ import annotations

import hashlib
from typing import Annotated

import cv2
import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import Response

from service.deps import AuthDep, ResourcesDep, SettingsDep
from service.schemas import ErrorOut

router = APIRouter(
    dependencies=[AuthDep],
    tags=["viewer"],
    responses={s: {"model": ErrorOut} for s in (401, 404, 422)},
)

JPEG_QUALITY = 85


def thumbnail(path: str, size: int) -> bytes | None:
    """JPEG bytes of the image at ``path`` scaled to a longest side of at most ``size`` px;
    None when it cannot be read or decoded."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        return None
    h, w = img.shape[:2]
    scale = size / max(h, w)
    if scale < 1:
        img = cv2.resize(
            img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA
        )
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return buf.tobytes() if ok else None


@router.get(
    "/images/{image_id:path}",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 304: {}, 404: {}},
)
def image(
    image_id: str,
    request: Request,
    res: ResourcesDep,
    s: SettingsDep,
    size: Annotated[int, Query(ge=16, le=2048, description="longest side, px")] = 256,
) -> Response:
    """A thumbnail of a database image, by the id the index lists it under."""
    meta = res.index.find(image_id)
    if meta is None or not meta.get("path"):
        raise HTTPException(404, f"no image {image_id!r} in the index")
    index_id = res.index.manifest.get("index_id") or ""
    etag = '"' + hashlib.sha256(f"{index_id}\0{image_id}\0{size}".encode()).hexdigest()[:32] + '"'
    cache = f"{'private' if s.api_key else 'public'}, max-age=86400"
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": cache})
    data = thumbnail(str(meta["path"]), size)
    if data is None:
        raise HTTPException(404, f"image {image_id!r} is listed but its file cannot be read")
    return Response(data, media_type="image/jpeg", headers={"ETag": etag, "Cache-Control": cache})


@router.get("/map/points")
def map_points(res: ResourcesDep, limit: Annotated[int, Query(ge=2, le=200_000)] = 20_000) -> dict:
    """The index's positions (degrees), every row or an even subsample, and their bounds."""
    loc = res.index.locations()
    n = len(loc)
    rows = np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).round().astype(int)
    pts = loc[rows]
    return {
        "count": n,
        "rows": rows.tolist(),
        "lat": np.round(pts[:, 0], 7).tolist(),
        "lon": np.round(pts[:, 1], 7).tolist(),
        "bounds": None
        if n == 0
        else {
            "lat": [float(loc[:, 0].min()), float(loc[:, 0].max())],
            "lon": [float(loc[:, 1].min()), float(loc[:, 1].max())],
        },
    }
