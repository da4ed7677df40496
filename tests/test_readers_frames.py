"""Frame sources: image folders (clip and DSEC/EventAD layouts) and video files via OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.frames import (
    ImageFolderFrames,
    VideoFrames,
    find_image_folder,
    open_frames,
    read_timestamps,
)


def _frames(n=4, h=12, w=16):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _write_folder(img_dir, ts_file, frames, times):
    img_dir.mkdir(parents=True, exist_ok=True)
    for i, rgb in enumerate(frames):
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), rgb[:, :, ::-1])  # OpenCV writes BGR
    ts_file.write_text("".join(f"{t}\n" for t in times))


@pytest.mark.parametrize("layout", ["clip", "eventad"])
def test_image_folder_layouts(tmp_path, layout):
    frames, times = _frames(), [10, 50_010, 100_010, 150_010]
    if layout == "clip":
        img_dir = tmp_path / "images"
    else:
        img_dir = tmp_path / "images" / "left" / "distorted"
    _write_folder(img_dir, tmp_path / "images" / "timestamps.txt", frames, times)
    assert find_image_folder(tmp_path)[0] == img_dir
    src = open_frames(tmp_path)
    assert isinstance(src, ImageFolderFrames) and len(src) == 4
    assert (src.width, src.height) == (16, 12) and src.fps == pytest.approx(20.0)
    got = list(src)
    assert [t for t, _ in got] == times
    for (_, rgb), ref in zip(got, frames, strict=True):
        assert rgb.dtype == np.uint8 and rgb.shape == (12, 16, 3)
        np.testing.assert_array_equal(rgb, ref)  # PNG is lossless; RGB order restored


def test_grayscale_and_pure_colour(tmp_path):
    img_dir = tmp_path / "images"
    img_dir.mkdir()
    red_bgr = np.zeros((4, 5, 3), np.uint8)
    red_bgr[..., 2] = 255
    cv2.imwrite(str(img_dir / "000000.png"), red_bgr)
    cv2.imwrite(str(img_dir / "000001.png"), np.full((4, 5), 77, np.uint8))
    (img_dir / "timestamps.txt").write_text("0\n50000\n")
    (_, a), (_, b) = list(open_frames(tmp_path))
    assert tuple(a[0, 0]) == (255, 0, 0)  # red in RGB
    assert tuple(b[0, 0]) == (77, 77, 77)


def test_timestamps_errors(tmp_path):
    f = tmp_path / "timestamps.txt"
    f.write_text("0\n10\n10\n")
    with pytest.raises(InputError, match="timestamp 2"):
        read_timestamps(f)
    f.write_text("0\n1.5\n")
    with pytest.raises(InputError, match="line 2"):
        read_timestamps(f)
    img_dir = tmp_path / "images"
    _write_folder(img_dir, img_dir / "timestamps.txt", _frames(3), [0, 1, 2, 3])
    with pytest.raises(InputError, match="one timestamp per image"):
        open_frames(tmp_path)
    with pytest.raises(InputError, match="no such"):
        open_frames(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        open_frames(tmp_path / "empty")


def test_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG")
    for i in range(6):
        writer.write(np.full((24, 32, 3), 40 * i, np.uint8))
    writer.release()
    src = open_frames(path)
    assert isinstance(src, VideoFrames) and src.fps == pytest.approx(25.0)
    got = list(src)
    assert [t for t, _ in got] == [0, 40_000, 80_000, 120_000, 160_000, 200_000]
    assert got[3][1].shape == (24, 32, 3)
    assert abs(int(got[3][1].mean()) - 120) <= 3  # lossy, but close
    shifted = list(VideoFrames(path, fps=10.0, t0_us=5))
    assert [t for t, _ in shifted][:2] == [5, 100_005]
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(InputError):
        VideoFrames(tmp_path / "junk.mp4")
