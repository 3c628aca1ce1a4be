"""Model input preprocessing, shared by training, export, the index builder and the service.

One spec dict (see ``docs/architecture.md``) describes how a modality's raw array becomes the
network input. It is stored in every checkpoint, in ``model.json`` and in the ONNX metadata, so
that no two stages can preprocess differently. numpy + OpenCV only (no torch).

Paper, Sec. IV-A: "we resize all the images with higher resolution to be consistent with event
frames and DAVIS RGB images" (346x260).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from evpr.core.errors import EvprError

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]

_INTERP = {
    "area": cv2.INTER_AREA,
    "linear": cv2.INTER_LINEAR,
    "nearest": cv2.INTER_NEAREST,
    "cubic": cv2.INTER_CUBIC,
}


def frame_grid(event_spec: dict[str, Any]) -> tuple[int, int]:
    """``(width, height)`` of the grid the event frames are built on, from a spec's ``event``
    part (:func:`default_spec`); the DAVIS346's 346 x 260 where an older spec lacks it."""
    return int(event_spec.get("frame_width") or 346), int(event_spec.get("frame_height") or 260)


def default_spec(
    width: int = 346,
    height: int = 260,
    frame_width: int = 346,
    frame_height: int = 260,
    frame: dict[str, Any] | None = None,
) -> dict[str, dict[str, Any]]:
    """The preprocessing spec for a ``width`` x ``height`` network input (both modalities).

    ``frame_width`` x ``frame_height`` is the grid the event frames are built on (the training
    sensor, DAVIS346 = 346x260 in the paper): events from a sensor of another size are mapped
    onto it before the frame is built. ``frame`` holds the event-frame parameters used in
    training (``dataclasses.asdict(FrameConfig)``); None means the paper's defaults.
    """
    return {
        "event": {
            "width": width,
            "height": height,
            "frame_width": frame_width,
            "frame_height": frame_height,
            "frame": dict(frame) if frame else None,
            "channels": 1,
            "scale": 1.0 / 255.0,
            "mean": [0.5],
            "std": [0.5],
            "interpolation": "area",
        },
        "image": {
            "width": width,
            "height": height,
            "channels": 3,
            "channel_order": "RGB",
            "scale": 1.0 / 255.0,
            "mean": list(IMAGENET_MEAN),
            "std": list(IMAGENET_STD),
            "interpolation": "area",
        },
    }


def resize_to_input(img: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    """Resize ``img`` (h, w[, c]) to the spec's network input size, as every stage does."""
    w, h = int(spec["width"]), int(spec["height"])
    if img.shape[1] == w and img.shape[0] == h:
        return img
    interp = _INTERP.get(spec.get("interpolation", "area"))
    if interp is None:
        raise EvprError(f"unknown interpolation {spec.get('interpolation')!r}")
    # INTER_AREA is only meaningful for shrinking; enlarge with linear.
    if interp == cv2.INTER_AREA and (img.shape[1] < w or img.shape[0] < h):
        interp = cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def _normalise(x: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    """(B,H,W,C) uint8 -> (B,C,H,W) float32, ``(x * scale - mean) / std``."""
    x = x.astype(np.float32) * np.float32(spec["scale"])
    mean = np.asarray(spec["mean"], dtype=np.float32)
    std = np.asarray(spec["std"], dtype=np.float32)
    x = (x - mean) / std
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def preprocess_event_frames(
    frames: np.ndarray | Sequence[np.ndarray], spec: dict[str, Any]
) -> np.ndarray:
    """Event frames -> network input.

    Args:
        frames: uint8 frames, (h, w) or (B, h, w) or a list of (h, w) arrays, as built by
            :func:`evpr.events.frame.event_frame` (0 on edges).
        spec: the ``"event"`` part of a preprocessing spec.

    Returns:
        float32 array (B, 1, H, W).
    """
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        frames = frames[None]
    out = []
    for f in frames:
        f = np.asarray(f)
        if f.ndim != 2 or f.dtype != np.uint8:
            raise EvprError(f"an event frame must be a 2-D uint8 array, got {f.dtype} {f.shape}")
        out.append(resize_to_input(f, spec)[..., None])
    if not out:
        raise EvprError("no event frames to preprocess")
    return _normalise(np.stack(out), spec)


def preprocess_images(
    images: np.ndarray | Sequence[np.ndarray], spec: dict[str, Any]
) -> np.ndarray:
    """Camera images -> network input.

    Args:
        images: BGR uint8 images as OpenCV reads them, (h, w, 3) each, or (B, h, w, 3); a
            grayscale (h, w) image is replicated to three channels.
        spec: the ``"image"`` part of a preprocessing spec.

    Returns:
        float32 array (B, 3, H, W) in the spec's channel order.
    """
    if isinstance(images, np.ndarray) and (
        images.ndim == 2 or (images.ndim == 3 and images.shape[-1] == 3)
    ):
        images = [images]
    out = []
    for img in images:
        img = np.asarray(img)
        if img.dtype != np.uint8:
            raise EvprError(f"an image must be uint8, got {img.dtype}")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.ndim != 3 or img.shape[2] != 3:
            raise EvprError(f"an image must be (h, w, 3) BGR, got shape {img.shape}")
        img = resize_to_input(img, spec)
        if spec.get("channel_order", "RGB") == "RGB":
            img = img[..., ::-1]
        out.append(img)
    if not out:
        raise EvprError("no images to preprocess")
    return _normalise(np.stack(out), spec)
