"""Camera sources (mintime.robots.camera) on real files: MJPG .avi videos written with
cv2.VideoWriter and PNG directories written with cv2.imwrite, in tmp_path.

Each frame k of the test media is uniform grey of level LEVELS[k] (one region is coloured in
some tests), so a frame's content tells which source frame it is even after MJPG's loss.
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mintime.errors import UserError
from mintime.robots.camera import (
    Camera,
    CameraTimeout,
    FileCamera,
    Frame,
    OpenCVCamera,
    SyntheticCamera,
    crop_option,
    make_camera,
)

cv2 = pytest.importorskip("cv2")

N_FRAMES = 12
LEVELS = [10 + 20 * k for k in range(N_FRAMES)]  # 10, 30, ..., 230: far apart after MJPG
H, W = 48, 64


def grey(k: int) -> np.ndarray:
    return np.full((H, W, 3), LEVELS[k], dtype=np.uint8)


def which(image: np.ndarray) -> int:
    """The source frame a (possibly lossy, resized) grey frame came from."""
    return int(np.argmin([abs(float(image.mean()) - level) for level in LEVELS]))


def write_video(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps,
                             (frames[0].shape[1], frames[0].shape[0]))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)  # BGR
    writer.release()
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return write_video(tmp_path / "grey.avi", [grey(k) for k in range(N_FRAMES)])


@pytest.fixture
def directory(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(N_FRAMES):
        cv2.imwrite(str(folder / f"frame_{k:03d}.png"), grey(k))
    (folder / "notes.txt").write_text("not an image")
    return folder


def test_sources_are_cameras() -> None:
    for camera in (OpenCVCamera(0), FileCamera("x.avi"), SyntheticCamera(lambda: grey(0))):
        assert isinstance(camera, Camera)


@pytest.mark.parametrize("source", ["video", "directory"])
def test_file_camera_order_and_looping(source: str, request: pytest.FixtureRequest) -> None:
    camera = FileCamera(request.getfixturevalue(source))
    camera.start()
    frames = [camera.latest() for _ in range(2 * N_FRAMES + 3)]
    camera.close()
    assert [which(f.image) for f in frames] == [k % N_FRAMES for k in range(2 * N_FRAMES + 3)]
    assert [f.index for f in frames] == list(range(2 * N_FRAMES + 3))
    assert all(f.image.dtype == np.uint8 and f.image.shape == (H, W, 3) for f in frames)
    times = [f.time for f in frames]
    assert times == sorted(times)


def test_file_camera_without_loop_ends(directory: Path) -> None:
    camera = FileCamera(directory, loop=False)
    camera.start()
    for _ in range(N_FRAMES):
        camera.latest()
    with pytest.raises(CameraTimeout, match="end of the file"):
        camera.latest()


def test_colours_come_out_rgb(tmp_path: Path) -> None:
    """A pure red frame (BGR (0, 0, 255) on disk) is red (R high) in the frames."""
    red_bgr = np.zeros((H, W, 3), dtype=np.uint8)
    red_bgr[..., 2] = 255
    folder = tmp_path / "red"
    folder.mkdir()
    cv2.imwrite(str(folder / "red.png"), red_bgr)
    camera = FileCamera(folder)
    camera.start()
    assert np.array_equal(camera.latest().image[0, 0], [255, 0, 0])
    video = FileCamera(write_video(tmp_path / "red.avi", [red_bgr] * 3))
    video.start()
    r, g, b = video.latest().image.reshape(-1, 3).mean(axis=0)
    assert r > 200 and g < 60 and b < 60


def test_crop_then_resize(tmp_path: Path) -> None:
    """The crop (top, left, height, width) is taken in source pixels, then resized to size."""
    image = np.zeros((H, W, 3), dtype=np.uint8)  # BGR on disk
    image[:, : W // 2] = (255, 0, 0)   # left half blue
    image[:, W // 2:] = (0, 255, 0)    # right half green
    image[: H // 4] = (0, 0, 255)      # top band red
    folder = tmp_path / "halves"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), image)
    # The right half below the red band, resized to 10 x 20.
    camera = FileCamera(folder, size=(10, 20), crop=(H // 4, W // 2, H - H // 4, W // 2))
    camera.start()
    frame = camera.latest().image
    assert frame.shape == (10, 20, 3)
    assert np.all(frame == (0, 255, 0))  # green, in RGB
    whole = FileCamera(folder, size=(24, 32))
    whole.start()
    assert whole.latest().image.shape == (24, 32, 3)
    # A crop that does not fit the frames is the user's mistake.
    too_big = FileCamera(folder, crop=(0, 0, H + 1, W))
    too_big.start()
    with pytest.raises(UserError, match="does not fit"):
        too_big.latest()


def test_crop_and_size_options() -> None:
    assert crop_option(None) is None
    assert crop_option("1, 2, 30, 40") == (1, 2, 30, 40)
    assert crop_option([0, 0, 5, 5]) == (0, 0, 5, 5)
    for bad in ("1,2,3", "a,b,c,d", (0, 0, 0, 5), (-1, 0, 5, 5), (0.5, 0, 5, 5)):
        with pytest.raises(UserError, match="crop"):
            crop_option(bad)
    with pytest.raises(UserError, match="size"):
        FileCamera("x.avi", size=(0, 5))


def test_opencv_camera_keeps_only_the_newest_frame(video: Path) -> None:
    """Playing at 200 fps to a reader that looks every 60 ms: each read is the newest frame
    (the one the thread holds, captured well within the reader's period), ~12 frames later
    than the last one read; the frames in between were dropped, never queued. (The bounds
    leave room for a loaded machine, where the capture thread may wait for a core.)"""
    camera = OpenCVCamera(video, fps=200)
    camera.start()
    try:
        frames = []
        for _ in range(6):
            time.sleep(0.06)
            frame = camera.latest()
            age = time.monotonic() - frame.time
            assert age < 0.1, f"a stale frame ({age * 1e3:.1f} ms old)"
            frames.append(frame)
        indexes = [f.index for f in frames]
        assert all(b - a >= 2 for a, b in itertools.pairwise(indexes)), indexes
        assert indexes[-1] - indexes[0] >= 25 and camera.dropped >= 20, indexes
        # The frame with running index i is source frame i mod 12 (the video loops).
        assert all(which(f.image) == f.index % N_FRAMES for f in frames)
        times = [f.time for f in frames]
        assert all(b > a for a, b in itertools.pairwise(times))
        # The same frame until a newer one came: no queue behind it.
        newest = camera.latest()
        assert camera.latest().index - newest.index <= 1
    finally:
        camera.close()


def test_opencv_camera_after_waits_for_a_newer_frame(directory: Path) -> None:
    camera = OpenCVCamera(directory, fps=50, size=(12, 16))
    camera.start()
    try:
        for _ in range(5):
            sent = time.monotonic()
            frame = camera.latest(after=sent, timeout=1.0)
            assert frame.time > sent
            assert frame.image.shape == (12, 16, 3)
            # At 50 fps a frame comes within ~20 ms.
            assert time.monotonic() - sent < 0.1
        start = time.monotonic()
        with pytest.raises(CameraTimeout, match="no frame captured after"):
            camera.latest(after=time.monotonic() + 10.0, timeout=0.05)
        assert 0.04 < time.monotonic() - start < 0.5
    finally:
        camera.close()


def test_opencv_camera_close_joins_its_thread(video: Path) -> None:
    camera = OpenCVCamera(video, fps=100)
    before = threading.active_count()
    camera.start()
    thread = camera._thread
    assert thread is not None and thread.is_alive() and thread.daemon
    camera.close()
    assert not thread.is_alive()
    assert threading.active_count() == before
    camera.close()  # idempotent
    with pytest.raises(RuntimeError, match="not started"):
        camera.latest()


def test_missing_and_unreadable_sources_are_user_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"no-such\.avi"):
        OpenCVCamera(tmp_path / "no-such.avi").start()
    with pytest.raises(UserError, match="/dev/video-none"):
        OpenCVCamera("/dev/video-none").start()
    with pytest.raises(UserError, match="no such"):
        FileCamera(tmp_path / "no-such-dir").start()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError, match="no images"):
        OpenCVCamera(empty).start()
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(b"not a video" * 100)
    with pytest.raises(UserError, match=r"garbage\.avi"):
        OpenCVCamera(garbage).start()


def test_synthetic_camera_copies_and_stamps() -> None:
    buffer = grey(3)
    camera = SyntheticCamera(lambda: buffer)
    camera.start()
    sent = time.monotonic()
    first = camera.latest(after=sent)
    assert first.time > sent and first.index == 0
    buffer[:] = 0  # the renderer reuses its array: the frame handed out does not change
    assert which(first.image) == 3
    second = camera.latest()
    assert second.index == 1 and second.time >= first.time and second.image.max() == 0
    small = SyntheticCamera(lambda: grey(5), size=(12, 16))
    assert small.latest().image.shape == (12, 16, 3)
    assert isinstance(small.latest(), Frame)


def test_make_camera(video: Path, directory: Path) -> None:
    def render() -> np.ndarray:
        return grey(0)

    assert isinstance(make_camera("sim", render=render), SyntheticCamera)
    with pytest.raises(UserError, match="sim"):
        make_camera("sim")
    assert isinstance(make_camera(0), OpenCVCamera)
    assert isinstance(make_camera("2"), OpenCVCamera)
    assert isinstance(make_camera("/dev/video0"), OpenCVCamera)
    assert isinstance(make_camera(str(video), size=(24, 32)), OpenCVCamera)
    file_camera = make_camera(f"file:{directory}", size=(24, 32), crop=(0, 0, 40, 60))
    assert isinstance(file_camera, FileCamera)
    file_camera.start()
    assert file_camera.latest().image.shape == (24, 32, 3)
    robot = SyntheticCamera(render)
    assert make_camera("robot", robot=robot) is robot
    with pytest.raises(UserError, match="robot"):
        make_camera("robot")
    with pytest.raises(UserError, match="camera must be"):
        make_camera(1.5)
