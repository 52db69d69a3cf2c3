"""Frames of a video file (PyAV, whose wheels bundle FFmpeg) or of a folder of images.

``pip install "facefit[video]"`` installs PyAV; image folders need only Pillow.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.animation.curves import check_fps
from facefit.errors import FacefitError, FileFormatError, InvalidInputError
from facefit.video import VIDEO_EXTRA_HINT

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Frame rate of an image folder unless ``fps`` is given.
DEFAULT_FOLDER_FPS = 30.0


def import_av():
    """PyAV, or a one-line :class:`FacefitError` naming the extra to install."""
    try:
        import av
    except ImportError:
        raise FacefitError("reading video files needs PyAV, which is not installed: "
                           f"{VIDEO_EXTRA_HINT}") from None
    return av


@dataclasses.dataclass
class VideoSource:
    """A sequence of RGB frames.

    Attributes
    ----------
    path : Path
    width, height : int
        Frame size in pixels.
    fps : float
        Frames per second used for times (the container's average rate, or ``fps``).
    n_frames : int or None
        The container's frame count when it states one (an estimate), else ``None``.
    kind : str
        ``"video"`` or ``"images"``.
    """

    path: Path
    width: int
    height: int
    fps: float
    n_frames: int | None
    kind: str
    _images: list[Path] = dataclasses.field(default_factory=list, repr=False)
    _fps_override: bool = False

    def frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """Yield ``(index, time_s, rgb (H, W, 3) uint8)`` in order.

        Raises
        ------
        FileFormatError
            When a frame cannot be decoded, or an image differs in size from the first.
        """
        if self.kind == "images":
            yield from self._image_frames()
            return
        av = import_av()
        try:
            container = av.open(str(self.path))
        except (av.FFmpegError, OSError) as exc:
            raise FileFormatError(str(self.path), f"cannot be read as a video: {exc}") from None
        try:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            start = None
            for k, frame in enumerate(container.decode(stream)):
                if self._fps_override or frame.pts is None or frame.time_base is None:
                    t = k / self.fps
                else:
                    t = float(frame.pts * frame.time_base)
                    start = t if start is None else start
                    t -= start
                yield k, t, frame.to_ndarray(format="rgb24")
        except av.FFmpegError as exc:
            raise FileFormatError(str(self.path), f"decoding failed: {exc}") from None
        finally:
            container.close()

    def _image_frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        from PIL import Image, UnidentifiedImageError

        for k, path in enumerate(self._images):
            try:
                with Image.open(path) as image:
                    rgb = np.asarray(image.convert("RGB"))
            except (OSError, UnidentifiedImageError) as exc:
                raise FileFormatError(str(path), f"cannot be read as an image: {exc}") from None
            if rgb.shape[:2] != (self.height, self.width):
                raise FileFormatError(str(path), f"is {rgb.shape[1]}×{rgb.shape[0]} px, but the "
                                                 f"first image is {self.width}×{self.height}")
            yield k, k / self.fps, rgb


def open_video(path: str | PathLike, *, fps: float | None = None) -> VideoSource:
    """Open a video file or a folder of images (sorted by name).

    Parameters
    ----------
    path : str or PathLike
    fps : float, optional
        Frame rate for the frame times: required meaning for image folders (default
        :data:`DEFAULT_FOLDER_FPS`); for a video file it replaces the container's timing.

    Raises
    ------
    FacefitError
        A missing path, an unreadable or empty video, a folder without images, or PyAV
        missing for a video file.
    """
    path = Path(path)
    if fps is not None:
        fps = check_fps(fps)
    if not path.exists():
        raise InvalidInputError(f"{path}: no such video file or image folder")
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise InvalidInputError(f"{path}: folder holds no images "
                                    f"({', '.join(IMAGE_SUFFIXES)})")
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(images[0]) as first:
                width, height = first.size
        except (OSError, UnidentifiedImageError) as exc:
            raise FileFormatError(str(images[0]), f"cannot be read as an image: {exc}") from None
        return VideoSource(path, width, height, fps or DEFAULT_FOLDER_FPS, len(images),
                           "images", images, fps is not None)
    av = import_av()
    if path.stat().st_size == 0:
        raise FileFormatError(str(path), "is empty (0 bytes)")
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(str(path), f"cannot be read as a video ({exc})") from None
    try:
        if not container.streams.video:
            raise FileFormatError(str(path), "holds no video stream")
        stream = container.streams.video[0]
        width, height = stream.codec_context.width, stream.codec_context.height
        rate = stream.average_rate or stream.guessed_rate
        n_frames = stream.frames or None
    finally:
        container.close()
    if not width or not height:
        raise FileFormatError(str(path), "video stream has no frame size")
    native = float(rate) if rate else None
    if fps is None and not native:
        log.warning("%s: no frame rate in the file; using %g fps", path, DEFAULT_FOLDER_FPS)
    return VideoSource(path, int(width), int(height), fps or native or DEFAULT_FOLDER_FPS,
                       n_frames, "video", [], fps is not None)
