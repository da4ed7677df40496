"""RGB frame sources: video files (OpenCV) and image folders with a timestamps file.

Every source iterates ``(t_us, rgb)`` with ``t_us`` an int (microseconds) and ``rgb`` a
uint8 array [H, W, 3] in RGB order, frames in time order.

- `VideoFrames`: ``cv2.VideoCapture``; t_i = t0_us + round(i * 1e6 / fps), fps from the file
  (CAP_PROP_FPS) unless given.
- `ImageFolderFrames`: PNG/JPEG files sorted by name plus a timestamps file (one integer per
  line, microseconds, strictly increasing, one line per image). Layouts found by
  `find_image_folder`: DSEC/EventAD ``images/left/distorted/%06d.png`` (or ``rectified``) +
  ``images/timestamps.txt``; our simulated clip ``images/*.png`` + ``images/timestamps.txt``;
  or a folder of images with its own ``timestamps.txt``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


def read_timestamps(path: str | Path) -> np.ndarray:
    """Integer microsecond timestamps, one per non-blank line ('#' comments allowed) [T] int64.

    Raises InputError unless they are integers and strictly increasing."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read timestamps ({exc})") from None
    values = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        try:
            values.append(int(s))
        except ValueError:
            raise InputError(
                path,
                f"line {no}",
                field="timestamp",
                expected="an integer (microseconds)",
                got=s[:40],
            ) from None
    t = np.array(values, dtype=np.int64)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            path,
            f"timestamp {i} not after the previous one",
            field="timestamp",
            expected=f"> {int(t[i - 1])}",
            got=int(t[i]),
        )
    return t


def _to_rgb(img: np.ndarray | None, source: Path) -> np.ndarray:
    import cv2

    if img is None:
        raise InputError(source, "not a readable image", expected="PNG/JPEG/BMP/TIFF")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise InputError(source, "", field="pixels", expected="8 or 16 bit", got=img.dtype)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class ImageFolderFrames:
    """Frames from image files with one timestamp each (see the module docstring)."""

    def __init__(self, image_dir: str | Path, timestamps: str | Path) -> None:
        import cv2

        self.image_dir = Path(image_dir)
        self.timestamps_path = Path(timestamps)
        if not self.image_dir.is_dir():
            raise InputError(self.image_dir, "no such image folder")
        self.files = sorted(
            p
            for p in self.image_dir.iterdir()
            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
        )
        if not self.files:
            raise InputError(self.image_dir, "no images", expected="*.png (or .jpg)")
        self.timestamps_us = read_timestamps(self.timestamps_path)
        if len(self.timestamps_us) != len(self.files):
            raise InputError(
                self.timestamps_path,
                "one timestamp per image",
                field="lines",
                expected=f"{len(self.files)} (images in {self.image_dir})",
                got=len(self.timestamps_us),
            )
        first = _to_rgb(cv2.imread(str(self.files[0]), cv2.IMREAD_UNCHANGED), self.files[0])
        self.height, self.width = first.shape[:2]
        d = np.diff(self.timestamps_us)
        self.fps = float(1e6 / np.median(d)) if d.size else None

    def __len__(self) -> int:
        return len(self.files)

    def read(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 [H, W, 3]."""
        import cv2

        path = self.files[i]
        rgb = _to_rgb(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), path)
        if rgb.shape[:2] != (self.height, self.width):
            raise InputError(
                path,
                "image size differs from the first frame",
                field="shape",
                expected=f"{self.height}x{self.width}",
                got=f"{rgb.shape[0]}x{rgb.shape[1]}",
            )
        return rgb

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(len(self.files)):
            yield int(self.timestamps_us[i]), self.read(i)


class VideoFrames:
    """Frames of a video file decoded by OpenCV; timestamps from the frame rate."""

    def __init__(self, path: str | Path, fps: float | None = None, t0_us: int = 0) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "no such video file")
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise InputError(self.path, "OpenCV cannot open this video")
            file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))  # container's estimate
        finally:
            cap.release()
        if fps is None:
            if not np.isfinite(file_fps) or file_fps <= 0:
                raise InputError(
                    self.path,
                    "the video does not state its frame rate",
                    field="--fps",
                    expected="a frame rate > 0",
                    got=file_fps,
                )
            fps = file_fps
        if not fps > 0:
            raise InputError("--fps", "", expected="> 0", got=fps)
        self.fps = float(fps)
        self.t0_us = int(t0_us)
        self.timestamps_us = None

    def __len__(self) -> int:
        return max(self.frame_count, 0)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    return
                yield self.t0_us + round(i * 1e6 / self.fps), _to_rgb(bgr, self.path)
                i += 1
        finally:
            cap.release()


def find_image_folder(path: str | Path) -> tuple[Path, Path]:
    """(image folder, timestamps file) for a DSEC/EventAD sequence, a clip or an image folder."""
    path = Path(path)
    candidates = [
        (path / "images" / "left" / "distorted", path / "images" / "timestamps.txt"),
        (path / "images" / "left" / "rectified", path / "images" / "timestamps.txt"),
        (path / "images", path / "images" / "timestamps.txt"),
        (path, path / "timestamps.txt"),
        (path / "left" / "distorted", path / "timestamps.txt"),
        (path, path.parent.parent / "timestamps.txt"),  # given images/left/distorted itself
    ]
    for img_dir, ts in candidates:
        if (
            img_dir.is_dir()
            and ts.is_file()
            and any(p.suffix.lower() in IMAGE_SUFFIXES for p in img_dir.iterdir())
        ):
            return img_dir, ts
    raise InputError(
        path,
        "no images with timestamps here",
        field="layout",
        expected="images/left/distorted/*.png + images/timestamps.txt, "
        "images/*.png + images/timestamps.txt, or *.png + timestamps.txt",
    )


def open_frames(path: str | Path, fps: float | None = None) -> ImageFolderFrames | VideoFrames:
    """A frame source for a video file or an image folder (see `find_image_folder`)."""
    path = Path(path)
    if path.is_dir():
        return ImageFolderFrames(*find_image_folder(path))
    if path.is_file():
        return VideoFrames(path, fps=fps)
    raise InputError(path, "no such video file or image folder")
