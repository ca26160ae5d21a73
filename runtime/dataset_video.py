"""Camera streams of a recording: background H.264 encoding, finalising and decoding.

While an episode runs, frames go through a bounded queue and a pipe to one encoder
process per camera (see :class:`VideoEncoder`), which writes fragmented MP4
(``frag_every_frame+empty_moov+default_base_moof``, x264 ``tune=zerolatency``:
no B-frames, no look-ahead), so a file cut by a crash still
decodes up to about the last frame encoded. At episode end the fragmented file is
remuxed (no re-encoding) into a plain MP4 under ``videos/``. Frame ``i`` has
presentation time ``i / fps`` [s].
"""

from __future__ import annotations

import fcntl
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import av
import numpy as np
from numpy.typing import NDArray

from .dataset_schema import VideoKey
from .dataset_stats import ImageStats

DEFAULT_OPTIONS: dict[str, str] = {
    "preset": "veryfast", "tune": "zerolatency", "crf": "23", "g": "10", "threads": "1",
}
_FRAGMENTED = {"movflags": "frag_every_frame+empty_moov+default_base_moof", "flush_packets": "1"}


def _open_stream(path: Path, video: VideoKey, fps: int, options: Mapping[str, str],
                 container_options: Mapping[str, str]) -> tuple[Any, Any]:
    container = av.open(str(path), "w", format="mp4", options=dict(container_options))
    stream = container.add_stream("libx264", rate=fps, options=dict(options))
    stream.width, stream.height, stream.pix_fmt = video.width, video.height, "yuv420p"
    return container, stream


def _encode(container: Any, stream: Any, frame: NDArray[np.uint8] | None, pts: int) -> None:
    """Encode one RGB frame (None flushes the encoder) and mux the packets."""
    picture = None
    if frame is not None:
        picture = av.VideoFrame.from_ndarray(frame, format="rgb24")
        picture.pts = pts
    for packet in stream.encode(picture):
        container.mux(packet)


class VideoEncoder:
    """Encodes one episode's frames, one child process per camera.

    PyAV holds the GIL while encoding (measured: 3-19 ms stalls per 640x480 frame),
    so encoding runs in ``python -m vlaconf.runtime.dataset_video`` children. The
    control thread only copies each frame into a bounded queue; a feeder thread
    writes it to the child's stdin pipe (the GIL is released during the write).
    The constructor waits until every child is ready (about 0.3 s, imports), so
    frames flow from the first step. ``submit`` blocks only when ``queue_size``
    frames are already waiting (back-pressure, never dropped frames). If this
    process dies, the children see EOF, encode every frame already in the pipe and
    close their files.
    """

    def __init__(self, directory: Path, videos: Sequence[VideoKey], *, fps: int,
                 options: Mapping[str, str], queue_size: int = 64) -> None:
        self.paths = {v.name: directory / f"{v.name}.mp4" for v in videos}
        self.stats: dict[str, dict[str, list[float]]] = {}
        self._queue: queue.Queue[tuple[str, NDArray[np.uint8]] | None] = queue.Queue(queue_size)
        self._error: BaseException | None = None
        self._children = {v.name: _spawn(self.paths[v.name], v, fps, options) for v in videos}
        for key, child in self._children.items():  # imports done: frames flow from step 0
            assert child.stdout is not None
            if child.stdout.readline() != b"ready\n":
                raise RuntimeError(f"video encoder for {key} did not start, see "
                                   f"{self.paths[key].with_suffix('.log')}")
        self._feeder = threading.Thread(target=self._feed, name="dataset-video", daemon=True)
        self._feeder.start()

    def submit(self, frames: Mapping[str, NDArray[np.uint8]]) -> None:
        """Queue one frame per camera (copied, so the caller may reuse its buffers)."""
        if self._error is not None:
            raise RuntimeError(f"video encoder failed: {self._error!r}") from self._error
        for key, frame in frames.items():
            self._queue.put((key, np.array(frame, copy=True, order="C")))

    def close(self) -> None:
        """Flush every stream and wait for the encoders; raises ``RuntimeError`` on failure."""
        self._queue.put(None)
        self._feeder.join()
        failures = []
        for key, child in self._children.items():
            assert child.stdout is not None
            out = child.stdout.read()
            child.stdout.close()
            if child.wait() != 0:
                log = self.paths[key].with_suffix(".log")
                failures.append(f"{key}: exit {child.returncode}, see {log}")
            else:
                self.stats[key] = json.loads(out)["stats"]
        if self._error is not None or failures:
            raise RuntimeError(f"video encoder failed: {self._error!r} {failures}")

    def _feed(self) -> None:
        while (item := self._queue.get()) is not None:
            key, frame = item
            if self._error is None:
                try:
                    _write_all(self._children[key], frame.data.cast("B"))
                except OSError as exc:  # a dead child: remember, keep draining the queue
                    self._error = exc
        for child in self._children.values():
            if child.stdin is not None:
                child.stdin.close()


def _spawn(path: Path, video: VideoKey, fps: int,
           options: Mapping[str, str]) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "vlaconf.runtime.dataset_video", str(path),
            str(video.height), str(video.width), str(fps), json.dumps(dict(options))]
    with path.with_suffix(".log").open("wb") as log:
        return subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=log, bufsize=0)


def _write_all(child: subprocess.Popen[bytes], data: memoryview) -> None:
    assert child.stdin is not None
    while data:
        written = child.stdin.write(data)
        data = data[written or 0:]


def _encoder_main(argv: Sequence[str]) -> None:
    """Child process: raw RGB frames on stdin -> fragmented MP4; prints stats JSON at EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # finish on EOF, even on Ctrl-C to the group
    path, height, width, fps, options = argv
    video = VideoKey(name="child", height=int(height), width=int(width))
    size = video.height * video.width * 3
    stats, count = ImageStats(), 0
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    data = sys.stdin.buffer.read(size)
    if len(data) == size:  # no file at all until a first frame arrives
        lock = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
        fcntl.flock(lock, fcntl.LOCK_EX)  # recovery waits for it (see rebuild)
        container, stream = _open_stream(Path(path), video, int(fps), json.loads(options),
                                         _FRAGMENTED)
        with container:
            while len(data) == size:
                frame = np.frombuffer(data, dtype=np.uint8).reshape(video.shape)
                _encode(container, stream, frame, count)
                stats.add(frame)
                count += 1
                data = sys.stdin.buffer.read(size)
            _encode(container, stream, None, 0)
    sys.stdout.write(json.dumps({"frames": count, "stats": stats.result(count)}))


def remux(src: Path, dst: Path) -> int:
    """Copy the packets of ``src`` into a plain (non-fragmented) MP4 ``dst``; returns frames."""
    count = 0
    with av.open(str(src)) as inp, av.open(str(dst), "w", format="mp4") as out:
        in_stream = inp.streams.video[0]
        out_stream = out.add_stream_from_template(in_stream)
        for packet in inp.demux(in_stream):
            if packet.dts is None:
                continue
            packet.stream = out_stream
            out.mux(packet)
            count += 1
    return count


def decode(path: Path, *, tolerate_truncation: bool = False) -> NDArray[np.uint8]:
    """All frames of ``path`` as (T, H, W, 3) uint8 RGB.

    With ``tolerate_truncation`` a cut or empty file yields the frames before the cut
    (possibly none) instead of raising ``av.FFmpegError``.
    """
    frames: list[NDArray[Any]] = []
    try:
        with av.open(str(path)) as container:
            frames.extend(f.to_ndarray(format="rgb24") for f in container.decode(video=0))
    except (av.FFmpegError, IndexError, OSError):
        if not tolerate_truncation:
            raise
    if not frames:
        return np.zeros((0, 0, 0, 3), dtype=np.uint8)
    return np.stack(frames)


def _wait_for_writer(path: Path, timeout_s: float = 10.0) -> None:
    """Wait until no encoder process holds ``path`` (an orphan finishing after a crash)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() > deadline:
                    return  # decode what is there; the cut tail is handled
                time.sleep(0.05)
    finally:
        os.close(fd)


def rebuild(src: Path, dst: Path, video: VideoKey, *, fps: int, length: int,
            options: Mapping[str, str]) -> tuple[int, dict[str, list[float]]]:
    """Re-encode what survives of a crashed ``src`` into ``dst`` with exactly ``length`` frames.

    Missing tail frames repeat the last decodable frame (black when none survived).
    Returns the number of filled frames and the image statistics of the surviving ones.
    """
    _wait_for_writer(src)
    frames = decode(src, tolerate_truncation=True)[:length]
    stats = ImageStats()
    for frame in frames:
        stats.add(frame)
    filler = frames[-1] if len(frames) else np.zeros(video.shape, dtype=np.uint8)
    container, stream = _open_stream(dst, video, fps, options, {})
    with container:
        for i in range(length):
            _encode(container, stream, frames[i] if i < len(frames) else filler, i)
        _encode(container, stream, None, 0)
    return length - len(frames), stats.result(length)


if __name__ == "__main__":
    _encoder_main(sys.argv[1:])
