"""Camera streams of a recording: background H.264 encoding, finalising and decoding.

While an episode runs, frames go through a bounded queue to one encoder thread that
writes fragmented MP4 (``frag_every_frame+empty_moov+default_base_moof``, x264
``tune=zerolatency``: no B-frames, no look-ahead), so a file cut by a crash still
decodes up to about the last frame encoded. At episode end the fragmented file is
remuxed (no re-encoding) into a plain MP4 under ``videos/``. Frame ``i`` has
presentation time ``i / fps`` [s].
"""

from __future__ import annotations

import queue
import threading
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
_STOP = None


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
    """Encodes one episode's frames of every camera in a background thread.

    ``submit`` copies the frames and returns at once unless ``queue_size`` frames are
    already waiting, in which case it blocks (back-pressure, never dropped frames).
    """

    def __init__(self, directory: Path, videos: Sequence[VideoKey], *, fps: int,
                 options: Mapping[str, str], queue_size: int = 64) -> None:
        self.paths = {v.name: directory / f"{v.name}.mp4" for v in videos}
        self._videos = tuple(videos)
        self._fps = fps
        self._options = dict(options)
        self._queue: queue.Queue[dict[str, NDArray[np.uint8]] | None] = queue.Queue(queue_size)
        self._error: BaseException | None = None
        self.frames = dict.fromkeys(self.paths, 0)
        self.stats = {v.name: ImageStats() for v in videos}
        self._thread = threading.Thread(target=self._run, name="dataset-video", daemon=True)
        self._thread.start()

    def submit(self, frames: Mapping[str, NDArray[np.uint8]]) -> None:
        """Queue one frame per camera (copied, so the caller may reuse its buffers)."""
        self._raise_error()
        self._queue.put({key: np.array(frame, copy=True) for key, frame in frames.items()})

    def close(self) -> None:
        """Flush and close every file; re-raises an encoder failure."""
        self._queue.put(_STOP)
        self._thread.join()
        self._raise_error()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"video encoder failed: {self._error!r}") from self._error

    def _run(self) -> None:
        outputs: dict[str, tuple[Any, Any]] = {}
        try:
            outputs = {v.name: _open_stream(self.paths[v.name], v, self._fps, self._options,
                                            _FRAGMENTED) for v in self._videos}
            while (item := self._queue.get()) is not _STOP:
                for key, frame in item.items():
                    _encode(*outputs[key], frame, self.frames[key])
                    self.stats[key].add(frame)
                    self.frames[key] += 1
            for container, stream in outputs.values():
                _encode(container, stream, None, 0)
        except BaseException as exc:  # kept for the control thread, which re-raises it
            self._error = exc
            while self._queue.get() is not _STOP:
                pass
        finally:
            for container, _ in outputs.values():
                container.close()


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


def rebuild(src: Path, dst: Path, video: VideoKey, *, fps: int, length: int,
            options: Mapping[str, str]) -> tuple[int, ImageStats]:
    """Re-encode what survives of a crashed ``src`` into ``dst`` with exactly ``length`` frames.

    Missing tail frames repeat the last decodable frame (black when none survived).
    Returns the number of filled frames and the image statistics of the real ones.
    """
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
    return length - len(frames), stats
