"""MP4 videos of the microscope view, written atomically (temporary file, rename), and
small JPEG stills of it as base64 text (for JSON records)."""

from __future__ import annotations

import base64
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from microhook.files import atomic_path


def write_video(
    path: Path, frames: Sequence[np.ndarray], fps: float, labels: Sequence[str] | None = None
) -> None:
    """Write RGB uint8 frames (H, W, 3) as MP4; ``labels`` are drawn top left, per frame."""
    path = Path(path)
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    if labels is not None and len(labels) != len(frames):
        raise ValueError(f"{path}: {len(labels)} labels for {len(frames)} frames")
    h, w = frames[0].shape[:2]
    with atomic_path(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise OSError(f"{path}: cannot open a video writer")
        try:
            for i, frame in enumerate(frames):
                bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
                if labels is not None:
                    cv2.putText(
                        bgr, labels[i], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1
                    )
                writer.write(bgr)
        finally:
            writer.release()


def jpeg_base64(image: np.ndarray, size: int | None = None, quality: int = 80) -> str:
    """An RGB uint8 image as base64 JPEG text, resized to ``size`` px square when given."""
    if size is not None:
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError(f"image {image.shape}: JPEG encoding failed")
    return base64.b64encode(data.tobytes()).decode("ascii")


def decode_jpeg_base64(text: str, where: str) -> np.ndarray:
    """The RGB uint8 image of ``jpeg_base64`` text; ``where`` names it in errors."""
    try:
        data = np.frombuffer(base64.b64decode(text, validate=True), np.uint8)
    except ValueError as err:
        raise ValueError(f"{where}: expected base64 JPEG text ({err})") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{where}: expected base64 JPEG text, got bytes that are not a JPEG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
