"""Camera sources for the robot tasks: the newest RGB frame, with its capture time.

The contract (`Camera`): ``start()`` opens the source (a `UserError` naming the source if it
cannot be opened), ``latest(after=None, timeout=1.0) -> Frame`` returns the newest frame, and
with ``after`` waits for a frame captured after that `time.monotonic()` instant (a
`CameraTimeout` when none came within `timeout` seconds), ``close()`` releases the source
(idempotent). A `Frame` is an RGB uint8 (H, W, 3) image that is never written again, the
`time.monotonic()` at which it was captured, and a running index (0, 1, 2, ... per camera).

Sources:

- `OpenCVCamera(source, size, crop, fps)`: a daemon thread reads a `cv2.VideoCapture` (a
  device index, /dev/videoN, a video file) or an image directory and keeps *only the newest
  frame* (latest-frame semantics: a slow reader never sees a queue of stale frames, old ones
  are dropped). Files and directories are played at `fps` (default: the video's own rate, 30
  for a directory) and loop; a live device runs at its own rate (`fps` is asked of the driver).
- `FileCamera(source, size, crop)`: frames of a video file or image directory, one per
  `latest()` call, in order, looping; no thread (deterministic, for tests and replays).
- `SyntheticCamera(render, size, crop)`: calls ``render()`` at each `latest()` (a simulated
  device's renderer); the frame's time is the call's.

Every source converts to RGB (OpenCV decodes BGR), applies the optional crop
``(top, left, height, width)`` in source pixels first, then resizes to ``size = (H, W)`` with
``cv2.INTER_AREA``. `make_camera(spec, ...)` builds a source from an option value.

Tested (tests/test_robot_camera.py) on MJPG .avi files written with cv2.VideoWriter and on PNG
directories: order, looping, crop and resize shapes, RGB order, frames dropped rather than
queued, increasing timestamps, `after` waiting, errors for missing sources, the thread joined
on close. No physical camera was attached: device indices and /dev/videoN go through the same
`cv2.VideoCapture` code path but were not run here.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mintime.errors import UserError

#: Image files an image directory may hold (read in sorted name order).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
#: The playback rate of an image directory when no fps is given.
DIRECTORY_FPS = 30.0
#: How long `start()` waits for an OpenCV source's first frame.
START_TIMEOUT = 5.0


@dataclass(frozen=True)
class Frame:
    """One camera frame: RGB uint8 (H, W, 3), its capture `time.monotonic()`, its index."""

    image: np.ndarray
    time: float
    index: int


class CameraTimeout(RuntimeError):
    """No frame (captured after the asked time) arrived within the timeout."""


@runtime_checkable
class Camera(Protocol):
    """A source of RGB frames: see the module docstring."""

    def start(self) -> None: ...

    def latest(self, after: float | None = None, timeout: float = 1.0) -> Frame: ...

    def close(self) -> None: ...


# -- options -------------------------------------------------------------------------------------

def crop_option(value: Any) -> tuple[int, int, int, int] | None:
    """``crop``: None, or (top, left, height, width) in source pixels (a sequence or the text
    "top,left,height,width"), or a UserError."""
    if value is None:
        return None
    text = value
    if isinstance(value, str):
        value = [part.strip() for part in value.split(",")]
    try:
        parts = [int(v) for v in value]
        if len(parts) != 4 or any(p != float(v) for p, v in zip(parts, value, strict=True)):
            raise ValueError
    except (TypeError, ValueError):
        raise UserError(f"crop must be (top, left, height, width), got {text!r}") from None
    top, left, height, width = parts
    if top < 0 or left < 0 or height < 1 or width < 1:
        raise UserError(f"crop must be (top, left, height, width) with top, left >= 0 and "
                        f"height, width >= 1, got {text!r}")
    return top, left, height, width


def size_option(value: Any) -> tuple[int, int] | None:
    """``size``: None (the source's size) or (H, W) of positive integers, or a UserError."""
    if value is None:
        return None
    try:
        height, width = value
        size = int(height), int(width)
        if size != (height, width) or min(size) < 1:
            raise ValueError
    except (TypeError, ValueError):
        raise UserError(f"camera size must be (height, width), got {value!r}") from None
    return size


class _Transform:
    """Crop (source pixels), then resize to (H, W) with INTER_AREA, then BGR -> RGB."""

    def __init__(self, name: str, size: tuple[int, int] | None,
                 crop: tuple[int, int, int, int] | None, bgr: bool) -> None:
        self.name = name
        self.size = size
        self.crop = crop
        self.bgr = bgr

    def __call__(self, source: np.ndarray) -> np.ndarray:
        """A new RGB array (never the source's memory: a renderer may reuse its array)."""
        image = source = np.asarray(source)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"camera {self.name}: expected a uint8 (H, W, 3) image, got "
                             f"{image.dtype} {image.shape}")
        if self.crop is not None:
            top, left, height, width = self.crop
            if top + height > image.shape[0] or left + width > image.shape[1]:
                raise UserError(f"camera {self.name}: crop {self.crop} does not fit in its "
                                f"{image.shape[0]} x {image.shape[1]} frames")
            image = image[top:top + height, left:left + width]
        if self.size is not None and image.shape[:2] != self.size:
            cv2 = _cv2()
            image = cv2.resize(image, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
        if self.bgr:
            image = image[..., ::-1]
        if image is source or np.shares_memory(image, source):
            return np.array(image, order="C")  # a copy: a Frame's image is never written again
        return np.ascontiguousarray(image)


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:  # pragma: no cover - opencv is in the test extras
        raise UserError("camera sources need OpenCV: pip install 'mintime[camera]' "
                        "(opencv-python-headless)") from None
    return cv2


# -- readers: where BGR frames come from ---------------------------------------------------------

class _Reader:
    """A BGR frame source: `read()` -> image or None at its end; `rewind()` for files."""

    live = False
    fps: float | None = None

    def read(self) -> np.ndarray | None:
        raise NotImplementedError

    def rewind(self) -> None:
        raise NotImplementedError

    def release(self) -> None:
        pass


class _CaptureReader(_Reader):
    def __init__(self, source: int | str, name: str, live: bool, fps: float | None) -> None:
        cv2 = _cv2()
        self.live = live
        self._capture = cv2.VideoCapture(source)
        if not self._capture.isOpened():
            self._capture.release()
            raise UserError(f"camera {name} could not be opened"
                            + (" (is it connected, and free?)" if live else ""))
        if live:
            self._capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue
            if fps is not None:
                self._capture.set(cv2.CAP_PROP_FPS, float(fps))
            self.fps = None
        else:
            native = self._capture.get(cv2.CAP_PROP_FPS)
            self.fps = float(fps) if fps is not None else (native if native > 0 else 30.0)

    def read(self) -> np.ndarray | None:
        ok, image = self._capture.read()
        return image if ok else None

    def rewind(self) -> None:
        self._capture.set(_cv2().CAP_PROP_POS_FRAMES, 0)

    def release(self) -> None:
        self._capture.release()


class _DirectoryReader(_Reader):
    def __init__(self, directory: Path, name: str, fps: float | None) -> None:
        self.files = sorted(p for p in directory.iterdir()
                            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.files:
            raise UserError(f"camera {name}: the directory holds no images "
                            f"({', '.join(IMAGE_SUFFIXES)})")
        self.name = name
        self.fps = float(fps) if fps is not None else DIRECTORY_FPS
        self._next = 0

    def read(self) -> np.ndarray | None:
        if self._next >= len(self.files):
            return None
        path = self.files[self._next]
        self._next += 1
        image = _cv2().imread(str(path), _cv2().IMREAD_COLOR)
        if image is None:
            raise UserError(f"camera {self.name}: cannot read image {path}")
        return image

    def rewind(self) -> None:
        self._next = 0


def _describe(source: Any) -> str:
    return repr(source) if not isinstance(source, str) else f"'{source}'"


def _open_reader(source: int | str | os.PathLike, fps: float | None) -> tuple[_Reader, str]:
    """A reader for a device index, /dev/videoN, a video file or an image directory."""
    name = _describe(source)
    if isinstance(source, bool):
        raise UserError(f"camera source must be an index or a path, got {source!r}")
    if isinstance(source, int | np.integer):
        return _CaptureReader(int(source), name, live=True, fps=fps), name
    text = os.fspath(source)
    if text.strip().isdigit():
        return _CaptureReader(int(text), name, live=True, fps=fps), name
    path = Path(text).expanduser()
    if path.is_dir():
        return _DirectoryReader(path, name, fps), name
    if text.startswith("/dev/"):
        if not path.exists():
            raise UserError(f"camera {name}: no such device")
        return _CaptureReader(str(path), name, live=True, fps=fps), name
    if not path.is_file():
        raise UserError(f"camera {name}: no such file, directory or device")
    return _CaptureReader(str(path), name, live=False, fps=fps), name


# -- sources -------------------------------------------------------------------------------------

class OpenCVCamera:
    """A thread that reads frames and keeps only the newest (see the module docstring).

    `source`: a device index (0), /dev/videoN, a video file or an image directory. `size`:
    the frames' (H, W) (None: the source's). `crop`: (top, left, height, width) in source pixels,
    applied before the resize. `fps`: the playback rate of a file or directory (default the
    video's own, 30 for a directory), or the rate asked of a live device.

    The thread stamps each frame with `time.monotonic()` right after the capture returned it,
    converts and resizes it there (so `latest()` costs nothing), and notifies waiting readers.
    `dropped` counts frames that were replaced before anyone read them.
    """

    def __init__(self, source: int | str | os.PathLike, size: Any = None, crop: Any = None,
                 fps: float | None = None) -> None:
        self.source = source
        self.size = size_option(size)
        self.crop = crop_option(crop)
        if fps is not None and not (isinstance(fps, int | float) and fps > 0):
            raise UserError(f"camera fps must be a positive number, got {fps!r}")
        self.fps = fps
        self.name = _describe(source)
        self.dropped = 0
        self._reader: _Reader | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._read_index = -1
        self._error: BaseException | None = None

    def start(self) -> None:
        """Open the source and start the capture thread; returns once the first frame came (a
        UserError if the source cannot be opened, a CameraTimeout if it sends nothing)."""
        if self._thread is not None:
            return
        self._reader, self.name = _open_reader(self.source, self.fps)
        self._transform = _Transform(self.name, self.size, self.crop, bgr=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera {self.name}",
                                        daemon=True)
        self._thread.start()
        try:
            self.latest(timeout=START_TIMEOUT)
        except BaseException:
            self.close()
            raise

    def _run(self) -> None:
        reader = self._reader
        assert reader is not None
        period = None if reader.live or not reader.fps else 1.0 / reader.fps
        due = time.monotonic()
        index = 0
        empty_rewinds = 0
        try:
            while not self._stop.is_set():
                if period is not None:
                    delay = due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                    # Keep the playback grid; re-anchor after a stall (no burst of frames).
                    due = max(due + period, time.monotonic())
                image = reader.read()
                captured = time.monotonic()
                if image is None:
                    if reader.live:
                        raise CameraTimeout(f"camera {self.name} stopped delivering frames")
                    empty_rewinds += 1
                    if empty_rewinds > 1:
                        raise UserError(f"camera {self.name}: no frame could be read")
                    reader.rewind()
                    continue
                empty_rewinds = 0
                frame = Frame(self._transform(image), captured, index)
                index += 1
                with self._cond:
                    if self._frame is not None and self._frame.index > self._read_index:
                        self.dropped += 1
                    self._frame = frame
                    self._cond.notify_all()
        except BaseException as error:  # reported to the readers by latest()
            with self._cond:
                self._error = error
                self._cond.notify_all()

    def latest(self, after: float | None = None, timeout: float = 1.0) -> Frame:
        """The newest frame; with `after`, the newest captured after that monotonic time,
        waiting up to `timeout` seconds for it (then a CameraTimeout)."""
        if self._thread is None:
            raise RuntimeError(f"camera {self.name} is not started: call start() first")
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._error is not None:
                    raise self._error
                frame = self._frame
                if frame is not None and (after is None or frame.time > after):
                    self._read_index = frame.index
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    waited = "" if after is None else f" captured after {after:.3f}"
                    raise CameraTimeout(f"camera {self.name}: no frame{waited} within "
                                        f"{timeout} s")
                self._cond.wait(remaining)

    def close(self) -> None:
        """Stop the thread (joined) and release the source; idempotent."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        if self._reader is not None and (thread is None or not thread.is_alive()):
            self._reader.release()
            self._reader = None

    def __enter__(self) -> OpenCVCamera:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FileCamera:
    """Frames of a video file or an image directory, the next one at each `latest()` call, in
    order, looping at the end (``loop=False``: a CameraTimeout at the end). No thread: the
    same calls give the same frames. A frame's time is when `latest()` read it."""

    def __init__(self, source: str | os.PathLike, size: Any = None, crop: Any = None,
                 loop: bool = True) -> None:
        self.source = source
        self.size = size_option(size)
        self.crop = crop_option(crop)
        self.loop = loop
        self.name = _describe(source)
        self._reader: _Reader | None = None
        self._index = 0

    def start(self) -> None:
        if self._reader is not None:
            return
        if isinstance(self.source, int) or os.fspath(self.source).startswith("/dev/"):
            raise UserError(f"camera {self.name}: FileCamera reads files and directories; use "
                            f"OpenCVCamera for a device")
        self._reader, self.name = _open_reader(self.source, None)
        self._transform = _Transform(self.name, self.size, self.crop, bgr=True)

    def latest(self, after: float | None = None, timeout: float = 1.0) -> Frame:
        if self._reader is None:
            raise RuntimeError(f"camera {self.name} is not started: call start() first")
        if after is not None:
            _sleep_until(after, timeout, self.name)
        image = self._reader.read()
        if image is None:
            if not self.loop:
                raise CameraTimeout(f"camera {self.name}: end of the file")
            self._reader.rewind()
            image = self._reader.read()
            if image is None:
                raise UserError(f"camera {self.name}: no frame could be read")
        frame = Frame(self._transform(image), time.monotonic(), self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        if self._reader is not None:
            self._reader.release()
            self._reader = None


class SyntheticCamera:
    """Frames rendered on demand: `render()` -> RGB uint8 (H, W, 3) from a simulated device's
    state, called at every `latest()`. The frame is a copy (the renderer may reuse its
    array); its time is the call's, so it is always "after" a command already sent."""

    def __init__(self, render: Callable[[], np.ndarray], size: Any = None,
                 crop: Any = None) -> None:
        self.render = render
        self.name = "sim"
        self._transform = _Transform("sim", size_option(size), crop_option(crop), bgr=False)
        self._index = 0

    def start(self) -> None:
        pass

    def latest(self, after: float | None = None, timeout: float = 1.0) -> Frame:
        if after is not None:
            _sleep_until(after, timeout, self.name)
        frame = Frame(self._transform(self.render()), time.monotonic(), self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        pass


def _sleep_until(after: float, timeout: float, name: str) -> None:
    """Wait until monotonic time `after` has passed (for sources that capture on demand)."""
    wait = after - time.monotonic()
    if wait >= timeout:
        raise CameraTimeout(f"camera {name}: no frame captured after {after:.3f} within "
                            f"{timeout} s")
    if wait > 0:
        time.sleep(wait)
    while time.monotonic() <= after:
        pass


def make_camera(spec: Any, size: Any = None, crop: Any = None,
                render: Callable[[], np.ndarray] | None = None, *, fps: float | None = None,
                robot: Camera | None = None) -> Camera:
    """A camera from an option value (not started):

    - ``"sim"``: `SyntheticCamera(render)` (the simulated device's renderer);
    - ``"robot"``: `robot`, the robot's own camera (Vector);
    - an int or a digit string: `OpenCVCamera(index)`; ``"/dev/videoN"``: that device;
    - ``"file:PATH"``: `FileCamera(PATH)` (frame by frame, deterministic);
    - a path: `OpenCVCamera(PATH)`, a video file or an image directory played at `fps`.
    """
    if isinstance(spec, str) and spec.strip() == "sim":
        if render is None:
            raise UserError("camera 'sim' needs a simulated device's renderer; with a real "
                            "robot give a camera index, /dev/videoN, a video or a directory")
        return SyntheticCamera(render, size, crop)
    if isinstance(spec, str) and spec.strip() == "robot":
        if robot is None:
            raise UserError("camera 'robot' is only for robots with their own camera")
        return robot
    if isinstance(spec, str) and spec.startswith("file:"):
        return FileCamera(spec[len("file:"):], size, crop)
    if isinstance(spec, bool) or not isinstance(spec, int | np.integer | str | os.PathLike):
        raise UserError(f"camera must be 'sim', an index, a device, a video or a directory, "
                        f"got {spec!r}")
    return OpenCVCamera(spec, size, crop, fps)
