"""The frames of a Brisbane-Event-VPR traverse (:mod:`evpr.datasets.brisbane`): the DAVIS346's
APS frames from a ROS1 bag (``/dvs/image_raw``, ``sensor_msgs/Image``; no ROS install) and the
consumer camera's frames from its video (OpenCV), each taken at the samples' times.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from evpr.core.errors import DatasetError

log = logging.getLogger(__name__)

SENSOR = (346, 260)  # DAVIS346
APS_TOPIC = "/dvs/image_raw"
APS_MAX_GAP_US = 200_000  # no APS frame for a sample farther than this in time


def _aps_to_bgr(msg) -> np.ndarray | None:
    h, w, enc = int(msg.height), int(msg.width), str(msg.encoding).lower()
    data = np.asarray(msg.data, dtype=np.uint8)
    if enc in ("mono8", "8uc1"):
        return data.reshape(h, int(msg.step))[:, :w].copy()
    if enc in ("bgr8", "rgb8", "8uc3"):
        img = data.reshape(h, int(msg.step))[:, : w * 3].reshape(h, w, 3)
        return img[..., ::-1].copy() if enc == "rgb8" else img.copy()
    if enc in ("mono16", "16uc1"):
        img = data.view(">u2" if msg.is_bigendian else "<u2").reshape(h, int(msg.step) // 2)[:, :w]
        return (img >> 8).astype(np.uint8)
    return None


def iter_aps_frames(bag: Path) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_us, image)`` of the valid 346 x 260 ``/dvs/image_raw`` frames, in bag order."""
    from rosbags.highlevel import AnyReader

    dropped = 0
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == APS_TOPIC]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp
            if int(stamp.sec) < 100 or (int(msg.width), int(msg.height)) != SENSOR:
                dropped += 1
                continue
            img = _aps_to_bgr(msg)
            if img is None:
                dropped += 1
                continue
            yield int(stamp.sec) * 1_000_000 + int(stamp.nanosec) // 1000, img
    if dropped:
        log.info(
            "%s: dropped %d APS messages (not %dx%d, stamp.secs < 100 or unknown encoding)",
            bag,
            dropped,
            *SENSOR,
        )


def nearest_frames(
    times_us: np.ndarray, frames: Iterable[tuple[int, np.ndarray]], max_gap_us: int = APS_MAX_GAP_US
) -> Iterator[np.ndarray | None]:
    """For each of the sorted ``times_us``, the frame nearest in time (or None beyond ``max_gap_us``).

    Streams ``frames`` (time-ordered ``(t_us, img)``) holding two frames at a time.
    """
    it = iter(frames)
    prev: tuple[int, np.ndarray] | None = None
    cur = next(it, None)
    for t in times_us:
        while cur is not None and cur[0] < t:
            prev, cur = cur, next(it, None)
        best = min(
            (c for c in (prev, cur) if c is not None),
            key=lambda c: abs(c[0] - int(t)),
            default=None,
        )
        yield best[1] if best is not None and abs(best[0] - int(t)) <= max_gap_us else None


def video_frames(
    path: Path, times_s: np.ndarray, size: tuple[int, int] | None
) -> Iterator[np.ndarray | None]:
    """Frames of the video at the sorted ``times_s`` (seconds from its first frame), resized."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetError(f"{path}: OpenCV cannot open this video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not fps or fps <= 0:
        raise DatasetError(f"{path}: video reports no frame rate")
    pos = -1  # index of the last frame grabbed
    cached_k, cached = -1, None
    try:
        for t in times_s:
            k = int(round(float(t) * fps))
            if k < 0:
                yield None
                continue
            if k != cached_k:
                if k > pos + 120:  # far ahead: seek rather than decode every frame
                    cap.set(cv2.CAP_PROP_POS_FRAMES, k)
                    pos = k - 1
                ok = True
                while ok and pos < k:
                    ok = cap.grab()
                    pos += 1
                frame = cap.retrieve()[1] if ok and pos == k else None
                if (
                    frame is not None
                    and size is not None
                    and (frame.shape[1], frame.shape[0]) != size
                ):
                    frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
                cached_k, cached = k, frame
            yield cached
    finally:
        cap.release()
