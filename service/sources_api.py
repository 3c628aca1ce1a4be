"""Event windows for the web viewer: uploaded recordings and dataset samples (routers).

| route | what |
|---|---|
| ``POST /recordings?name=FILE[&sensor=WxH]`` | upload a recording (the file's bytes as the body); its id, geometry, time range |
| ``GET /recordings/{id}`` | the same description |
| ``GET /recordings/{id}/window?t_end_us=&window_ms=`` | packed events of one window (``application/octet-stream``) |
| ``GET /samples`` | the test samples of ``--dataset`` with their ground truth |
| ``GET /samples/{traverse}/{index}/window?window_ms=`` | packed events of a sample's window |

A window's description travels in ``X-Evpr-*`` headers (width, height, t_start_us, t_end_us,
events; lat and lon for samples); the body is ready for ``POST /localize?width=&height=``.
All routes sit behind the API key when one is set.
"""

from __future__ import annotations

import logging
from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import Response

from evpr.core.errors import EvprError
from evpr.events.types import parse_sensor
from service.deps import AuthDep, SettingsDep
from service.recordings import DatasetSamples, RecordingStore, SharedRecordingStore, packed_window
from service.schemas import ErrorOut

log = logging.getLogger(__name__)

router = APIRouter(
    dependencies=[AuthDep],
    tags=["viewer"],
    responses={s: {"model": ErrorOut} for s in (401, 404, 413, 422)},
)

WindowMs = Annotated[float, Query(gt=0, le=10_000, description="window length, ms")]


async def get_recordings(request: Request) -> RecordingStore | SharedRecordingStore:
    return request.app.state.recordings


async def get_samples(request: Request) -> DatasetSamples:
    samples = request.app.state.samples
    if samples is None:
        raise HTTPException(404, "no dataset: start the service with --dataset DIR")
    return samples


RecordingsDep = Annotated[RecordingStore | SharedRecordingStore, Depends(get_recordings)]
SamplesDep = Annotated[DatasetSamples, Depends(get_samples)]


def _window_response(body: bytes, meta: dict) -> Response:
    headers = {f"X-Evpr-{k.replace('_', '-')}": str(v) for k, v in meta.items()}
    headers["Cache-Control"] = "no-store"
    return Response(body, media_type="application/octet-stream", headers=headers)


def _sensor(value: str | None) -> tuple[int, int] | None:
    """The ``sensor`` query parameter (:func:`evpr.events.types.parse_sensor`); absent or
    empty is None, a bad one a 422."""
    if not value:
        return None
    try:
        return parse_sensor(value, "sensor")
    except EvprError as exc:
        raise HTTPException(422, str(exc)) from None


@router.post("/recordings")
async def upload_recording(
    request: Request,
    store: RecordingsDep,
    s: SettingsDep,
    name: Annotated[str, Query(min_length=1, max_length=255, description="file name")],
    sensor: Annotated[str | None, Query(description="WxH when the file does not say")] = None,
) -> dict:
    """Decode an uploaded recording (any format the readers support) and keep it."""
    geometry = _sensor(sensor)
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > s.max_upload_bytes:
        raise HTTPException(413, f"recording of {declared} bytes exceeds {s.max_upload_bytes}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > s.max_upload_bytes:
            raise HTTPException(413, f"recording exceeds the limit of {s.max_upload_bytes} bytes")
        chunks.append(chunk)
    if size == 0:
        raise HTTPException(422, "empty body: send the recording's bytes")
    data = b"".join(chunks)
    try:
        rec = await anyio.to_thread.run_sync(lambda: store.add(name, data, geometry))
    except EvprError as exc:
        raise HTTPException(422, f"cannot read {name}: {exc}") from None
    log.info("recording %s: %s (%s, %d events)", rec.id, rec.name, rec.format, len(rec.stream))
    return rec.info()


@router.get("/recordings/{rec_id}")
def recording_info(rec_id: str, store: RecordingsDep) -> dict:
    rec = store.get(rec_id)
    if rec is None:
        raise HTTPException(404, f"no recording {rec_id!r} (uploads are kept while few; re-upload)")
    return rec.info()


@router.get("/recordings/{rec_id}/window", response_class=Response)
def recording_window(
    rec_id: str,
    store: RecordingsDep,
    window_ms: WindowMs = 25.0,
    t_end_us: Annotated[int | None, Query(description="window end; default the last event")] = None,
) -> Response:
    rec = store.get(rec_id)
    if rec is None:
        raise HTTPException(404, f"no recording {rec_id!r} (uploads are kept while few; re-upload)")
    body, meta = packed_window(rec.stream, t_end_us, int(round(window_ms * 1000)))
    return _window_response(body, meta)


@router.get("/samples")
def list_samples(samples: SamplesDep) -> dict:
    """The dataset's test samples: traverse, index, t_us and ground-truth lat, lon."""
    return {"dataset": str(samples.root), "split": samples.split, "samples": samples.list()}


@router.get("/samples/{traverse}/{index}/window", response_class=Response)
def sample_window(
    traverse: str, index: int, samples: SamplesDep, window_ms: WindowMs = 25.0
) -> Response:
    try:
        body, meta = samples.window(traverse, index, int(round(window_ms * 1000)))
    except KeyError as exc:
        raise HTTPException(404, str(exc.args[0])) from None
    return _window_response(body, meta)
