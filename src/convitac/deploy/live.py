"""Live sources on a robot: cameras and vision-based tactile sensors through OpenCV, or video files.

A GelSight Mini and a DIGIT are UVC cameras, so every stream is a :class:`Source`: a camera index
(``0``), a device path (``/dev/video2``), an RTSP/HTTP URL (all three read with OpenCV, ``pip
install convitac[live]``) or a video file (read with PyAV, its frames at their own times, which is
how the tests run the live paths). Each source runs in a thread of its own, at its own rate, with
its own timestamps (seconds from the recording's start; a file's own frame times); a file is
paced at its own frame rate unless ``pace=False``.

:func:`merged` yields every source's frames in time order and names a source that cannot be
opened, stalls (no frame for ``stall_s`` seconds) or, for a live one, ends. :func:`record` writes
them into a LeRobot v3.0 dataset (:class:`~convitac.data.formats.lerobot_writer.LeRobotWriter`);
:func:`predict_live` runs a model on rolling windows, the tactile frame of each camera frame paired
by timestamp (the nearest, as ``predict --pair time`` pairs two videos).
"""

from __future__ import annotations

import json
import os
import queue
import select
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from convitac.data.decode import optional_module
from convitac.errors import UserError

END = None  # what a source's queue holds after its last frame


class SourceError(UserError):
    """A source that cannot be opened, stalled or ended: its name is in the message."""


def _is_file(spec: str) -> bool:
    return "://" not in spec and not spec.isdigit() and not spec.startswith("/dev/")


class Source:
    """One stream of frames, read in a thread: ``(t seconds, (H, W, 3) uint8 RGB)`` per frame.

    ``name`` is what messages and dataset keys call it; ``stall_s`` how long without a frame
    counts as a stall (live sources; default ten frame periods, at least 2 s).
    """

    def __init__(
        self, spec: str, name: str, pace: bool = True, stall_s: float | None = None
    ) -> None:
        self.spec, self.name, self.pace = str(spec), name, pace
        self.is_file = _is_file(self.spec)
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=64)
        self.fps = 30.0
        self.frames = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._open()
        self.stall_s = stall_s if stall_s is not None else max(2.0, 10.0 / self.fps)

    def _open(self) -> None:
        if self.is_file:
            av = optional_module("av", "video", "reading video files")
            if not Path(self.spec).is_file():
                raise SourceError(f"{self.name} source {self.spec}: no such video file")
            try:
                self._container = av.open(self.spec)
                stream = self._container.streams.video[0]
            except (av.error.FFmpegError, OSError, IndexError) as e:  # type: ignore[attr-defined]
                raise SourceError(
                    f"{self.name} source {self.spec}: unreadable video ({e})"
                ) from None
            self.fps = float(stream.average_rate or stream.guessed_rate or 30)
            self._stream = stream
            return
        cv2 = optional_module("cv2", "live", "reading cameras")
        cap = cv2.VideoCapture(int(self.spec) if self.spec.isdigit() else self.spec)
        if not cap.isOpened():
            raise SourceError(
                f"{self.name} source {self.spec}: cannot be opened (no such camera index, device "
                "or URL, or it is in use by another process)"
            )
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or 30.0
        self._cap = cap

    def start(self, t0: float) -> None:
        """Begin reading; live timestamps count from ``t0`` (``time.monotonic()``)."""
        self._t0 = t0
        self._thread = threading.Thread(target=self._run, name=f"source-{self.name}", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for t, frame in self._frames():
                if self._stop.is_set() or not self._put((t, frame)):
                    return
                self.frames += 1
        except Exception as e:  # a decoder or device failure ends the stream with its reason
            self.error = f"{type(e).__name__}: {e}"
        self._put(END)

    def _frames(self) -> Iterator[tuple[float, np.ndarray]]:
        if self.is_file:
            start = None
            for frame in self._container.decode(self._stream):
                t = float(frame.time) if frame.time is not None else self.frames / self.fps
                start = t if start is None else start
                if self.pace:  # the file's own frame rate, from when the source started
                    delay = self._t0 + (t - start) - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                yield t, frame.to_ndarray(format="rgb24")
            return
        cv2 = optional_module("cv2", "live", "reading cameras")
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok:
                return
            yield time.monotonic() - self._t0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def get(self) -> Any:
        """The next ``(t, frame)``, or :data:`END`; a stall raises :class:`SourceError`."""
        try:
            return self.queue.get(timeout=self.stall_s)
        except queue.Empty:
            raise SourceError(
                f"{self.name} source {self.spec} stalled: no frame for {self.stall_s:.1f} s "
                f"(after {self.frames} frames)"
            ) from None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self.is_file:
            self._container.close()
        else:
            self._cap.release()


def merged(sources: list[Source]) -> Iterator[tuple[str, float, np.ndarray]]:
    """Every source's frames in time order, as ``(name, t, frame)``, until every source ended.

    A live source that ends (a camera unplugged, a stream closed) raises :class:`SourceError`; a
    file that ends is the end of its stream."""
    t0 = time.monotonic()
    for s in sources:
        s.start(t0)
    heads: dict[str, Any] = {}
    ended: set[str] = set()
    by_name = {s.name: s for s in sources}
    while True:
        for name, s in by_name.items():
            if name in heads or name in ended:
                continue
            item = s.get()
            if item is END:
                if s.error:
                    raise SourceError(f"{name} source {s.spec} failed: {s.error}")
                if not s.is_file:
                    raise SourceError(
                        f"{name} source {s.spec} ended after {s.frames} frames (the device or "
                        "stream stopped sending)"
                    )
                ended.add(name)
            else:
                heads[name] = item
        if not heads:
            return
        name = min(heads, key=lambda n: heads[n][0])
        t, frame = heads.pop(name)
        yield name, t, frame


def open_sources(specs: dict[str, str], pace: bool, stall_s: float | None = None) -> list[Source]:
    """Open every source (name -> spec) or close those opened and raise for the first that fails."""
    out: list[Source] = []
    try:
        for name, spec in specs.items():
            out.append(Source(spec, name, pace, stall_s))
    except BaseException:
        for s in out:
            s.close()
        raise
    return out


# ---- recording ---------------------------------------------------------------------------------
@dataclass
class EpisodeReport:
    """What one recorded episode holds, per stream: frames, seconds, the mean rate and the frames
    that look dropped (a gap over 1.5 nominal frame periods)."""

    episode: int
    task: str
    streams: dict[str, dict[str, float]] = field(default_factory=dict)

    def line(self) -> str:
        parts = [
            f"{k} {int(s['frames'])} frames, {s['rate']:.1f}/s of {s['nominal']:.0f}, "
            f"{int(s['dropped'])} dropped"
            for k, s in self.streams.items()
        ]
        return f"episode {self.episode} ({self.task!r}): " + "; ".join(parts)


def stream_report(times: np.ndarray, nominal: float) -> dict[str, float]:
    gaps = np.diff(times)
    period = 1.0 / nominal
    dropped = float(np.sum(np.maximum(np.round(gaps / period) - 1, 0)[gaps > 1.5 * period]))
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    return {
        "frames": float(len(times)),
        "seconds": span,
        "rate": (len(times) - 1) / span if span > 0 else 0.0,
        "nominal": nominal,
        "dropped": dropped,
    }


def _key_pressed() -> bool:
    """Enter on a terminal ends an episode (nothing to read elsewhere)."""
    if not sys.stdin.isatty():
        return False
    ready, _, _ = select.select([sys.stdin], [], [], 0)
    if ready:
        sys.stdin.readline()
        return True
    return False


def record(
    root: str | Path,
    vision: dict[str, str],
    touch: dict[str, str],
    task: str,
    episodes: int = 1,
    episode_seconds: float | None = None,
    codec: str = "h264",
    pace: bool = True,
    stall_s: float | None = None,
    say: Callable[[str], None] = print,
) -> list[EpisodeReport]:
    """Record ``episodes`` episodes labelled ``task`` into the LeRobot v3.0 dataset at ``root``
    (appended to one that is there). ``vision`` and ``touch`` map camera names to sources
    (``{"cam": "0"}``, ``{"gel": "/dev/video2"}``); the keys are ``observation.images.<name>``,
    the first vision camera the primary one. An episode ends after ``episode_seconds`` of the
    primary stream, on Enter at a terminal, or when a file source ends (which ends the recording).
    Ctrl-C drops the episode in progress and keeps the ones before it."""
    from convitac.data.formats.lerobot_writer import LeRobotWriter

    names = {**vision, **touch}
    if len(names) != len(vision) + len(touch):
        raise UserError(f"source names must differ, got {list(vision)} and {list(touch)}")
    sources = open_sources(names, pace, stall_s)
    keys = {n: f"observation.images.{n}" for n in names}
    primary = next(iter(vision))
    fps = {keys[s.name]: s.fps for s in sources}
    reports: list[EpisodeReport] = []
    writer = LeRobotWriter(root, [keys[n] for n in names], fps, codec)
    stream = merged(sources)
    pending: tuple[str, float, np.ndarray] | None = None
    try:
        for _ in range(episodes):
            writer.begin(task)
            start: float | None = None
            done = False
            while not done:
                item = pending or next(stream, None)
                pending = None
                if item is None:  # every source ended
                    break
                name, t, frame = item
                if start is None:
                    if name != primary:
                        continue  # an episode starts at a camera frame
                    start = t
                if t < start:
                    continue
                if name == primary and episode_seconds and t - start >= episode_seconds:
                    pending, done = item, True  # this frame starts the next episode
                    break
                writer.add(keys[name], t - start, frame)
                if name == primary and _key_pressed():
                    done = True
            if start is None:
                writer.abort()
                break
            summary = writer.end()
            report = EpisodeReport(summary["episode"], task)
            for n in names:
                report.streams[n] = stream_report(summary["streams"][keys[n]], fps[keys[n]])
            reports.append(report)
            say(report.line())
            if not done:
                break  # the sources ended
    except KeyboardInterrupt:
        writer.abort()
        say(
            f"interrupted: the episode in progress was dropped; {writer.num_episodes} kept in {root}"
        )
    except BaseException:
        writer.abort()
        raise
    finally:
        for s in sources:
            s.close()
    return reports


# ---- predicting on live streams -------------------------------------------------------------
def predict_live(
    predictor: Any,
    vision: str,
    touch: str,
    stride: int = 1,
    top_k: int = 3,
    out: str | Path | None = None,
    video: str | Path | None = None,
    show: bool = False,
    pace: bool = True,
    stall_s: float | None = None,
) -> dict[str, Any]:
    """Predict on rolling windows of two live sources; one JSON line per prediction (source
    timestamps, label, probabilities, latency) to ``out`` (a ``.jsonl`` file) or stdout. Each
    camera frame is paired with the tactile frame nearest in time (decided once the next tactile
    frame has arrived). ``video`` writes the frames side by side with the prediction;
    ``show`` opens a window where a display exists. Returns a summary."""
    sources = open_sources({"vision": vision, "touch": touch}, pace, stall_s)
    stream = predictor.stream(stride, top_k)
    sink = open(out, "w") if out else sys.stdout  # closed below
    annot = _Annotator(video) if video else None
    if show and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print("note: --show needs a display; none here, so no window", file=sys.stderr)
        show = False
    waiting: list[tuple[int, float, np.ndarray]] = []  # camera frames awaiting their touch frame
    before: tuple[int, float, np.ndarray] | None = None  # the last tactile frame
    counts = {"vision": 0, "touch": 0, "predictions": 0}
    latencies: list[float] = []
    t_start = time.monotonic()

    def emit(i: int, tv: float, vf: np.ndarray, touch_frame: tuple[int, float, np.ndarray]) -> None:
        j, tt, tf = touch_frame
        t0 = time.perf_counter()
        pred = stream.push(vf[None], tf[None])
        if pred is None:
            return
        ms = 1000 * (time.perf_counter() - t0)
        latencies.append(ms)
        counts["predictions"] += 1
        row = {
            "frame": i,
            "vision_t": round(tv, 6),
            "touch_frame": j,
            "touch_t": round(tt, 6),
            "predicted": pred.label,
            "class": pred.name,
            "probability": pred.probability,
            "top": [{"class": n, "probability": p} for n, p in pred.top],
            "latency_ms": round(ms, 3),
        }
        sink.write(json.dumps(row) + "\n")
        sink.flush()
        if annot is not None or show:
            frame = _side_by_side(vf, tf, f"{pred.name} {pred.probability:.2f}")
            if annot is not None:
                annot.write(frame)
            if show:
                cv2 = optional_module("cv2", "live", "--show")
                cv2.imshow("convitac", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                cv2.waitKey(1)

    def nearest(tv: float, after: tuple[int, float, np.ndarray] | None) -> Any:
        if before is None:
            return after
        if after is None or abs(before[1] - tv) <= abs(after[1] - tv):
            return before
        return after

    interrupted = False
    try:
        for name, t, frame in merged(sources):
            if name == "vision":
                waiting.append((counts["vision"], t, frame))
                counts["vision"] += 1
                continue
            now = (counts["touch"], t, frame)
            counts["touch"] += 1
            while waiting and waiting[0][1] <= t:  # the first tactile frame at or after them
                i, tv, vf = waiting.pop(0)
                emit(i, tv, vf, nearest(tv, now))
            before = now
        for i, tv, vf in waiting:  # after the tactile stream's last frame
            if before is not None:
                emit(i, tv, vf, before)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for s in sources:
            s.close()
        if sink is not sys.stdout:
            sink.close()
        if annot is not None:
            annot.close()
    summary = {
        "vision_frames": counts["vision"],
        "touch_frames": counts["touch"],
        "predictions": counts["predictions"],
        "seconds": time.monotonic() - t_start,
        "latency_ms_median": float(np.median(latencies)) if latencies else None,
        "interrupted": interrupted,
    }
    return summary


def _side_by_side(vision: np.ndarray, touch: np.ndarray, text: str) -> np.ndarray:
    """The camera and tactile frames side by side at the camera's height, with ``text`` on top."""
    from PIL import Image, ImageDraw

    h = vision.shape[0]
    tim = Image.fromarray(touch).resize((max(1, touch.shape[1] * h // touch.shape[0]), h))
    canvas = Image.new("RGB", (vision.shape[1] + tim.size[0], h))
    canvas.paste(Image.fromarray(vision), (0, 0))
    canvas.paste(tim, (vision.shape[1], 0))
    draw = ImageDraw.Draw(canvas)
    draw.rectangle((0, 0, min(canvas.size[0], 8 + 7 * len(text)), 14), fill=(0, 0, 0))
    draw.text((4, 2), text, fill=(255, 255, 0))
    arr = np.asarray(canvas)
    return arr[: arr.shape[0] - arr.shape[0] % 2, : arr.shape[1] - arr.shape[1] % 2]


class _Annotator:
    """An mp4 of the annotated side-by-side frames (``predict --live --video OUT.mp4``)."""

    def __init__(self, path: str | Path) -> None:
        self.av = optional_module("av", "video", "--video")
        self.path = Path(path)
        self.container: Any = None
        self.stream: Any = None

    def write(self, frame: np.ndarray) -> None:
        if self.container is None:
            self.container = self.av.open(str(self.path), "w")
            self.stream = self.container.add_stream("libx264", rate=30)
            self.stream.height, self.stream.width = frame.shape[:2]
            self.stream.pix_fmt = "yuv420p"
        for packet in self.stream.encode(self.av.VideoFrame.from_ndarray(frame, format="rgb24")):
            self.container.mux(packet)

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
