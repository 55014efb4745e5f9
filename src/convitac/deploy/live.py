"""Live sources on a robot: cameras and vision-based tactile sensors through OpenCV, or video files.

A GelSight Mini and a DIGIT are UVC cameras, so every stream is a :class:`Source`: a camera index
(``0``), a device path (``/dev/video2``), an RTSP/HTTP URL (all three read with OpenCV, ``pip
install convitac[live]``) or a video file (read with PyAV, its frames at their own times, which is
how the tests run the live paths). Each source runs in a thread of its own, at its own rate, with
its own timestamps (seconds from the recording's start; a file's own frame times); a file is
paced at its own frame rate unless ``pace=False``.

:func:`merged` yields every source's frames in time order and names a source that cannot be
opened, stalls (no frame for ``stall_s`` seconds) or, for a live one, ends. :func:`record` writes
them into a LeRobot v3.0 dataset (:class:`~convitac.data.formats.lerobot_writer.LeRobotWriter`),
every episode cut to the span all its streams cover;
:func:`predict_live` runs a model on rolling windows, the tactile frame of each camera frame paired
by timestamp (the nearest, as ``predict --pair time`` pairs two videos).
"""

from __future__ import annotations

import json
import math
import os
import queue
import select
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from convitac.data.decode import optional_module
from convitac.errors import UserError

END = None  # what a source's queue holds after its last frame
TIE = 1e-6  # seconds: two streams' frame times this close are one instant


class SourceError(UserError):
    """A source that cannot be opened, stalled or ended: its name is in the message."""


def _is_file(spec: str) -> bool:
    return "://" not in spec and not spec.isdigit() and not spec.startswith("/dev/")


def check_seconds(value: float, what: str) -> float:
    """``value`` where it is a finite number of seconds above 0, else a :class:`UserError` that
    names ``what`` (the option) and the value."""
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"{what} must be a finite number of seconds > 0, got {value}")
    return value


def source_identity(spec: str) -> str:
    """What a source spec opens, so that two specs of one camera or file are told apart from two
    sources: a file's or a device's real path (camera index N is ``/dev/videoN``, the device
    OpenCV opens for it on Linux), a URL as given."""
    if "://" in spec:
        return spec.rstrip("/")
    if spec.isdigit():
        spec = f"/dev/video{int(spec)}"
    return os.path.realpath(spec)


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
        self.ended = False  # its last frame was read (set by :func:`merged`)
        self.size: tuple[int, int] | None = None  # (height, width) where the source says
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
            h, w = stream.codec_context.height, stream.codec_context.width
            self.size = (int(h), int(w)) if h and w else None
            return
        cv2 = optional_module("cv2", "live", "reading cameras")
        cap = cv2.VideoCapture(int(self.spec) if self.spec.isdigit() else self.spec)
        if not cap.isOpened():
            raise SourceError(
                f"{self.name} source {self.spec}: cannot be opened (no such camera index, device "
                "or URL, or it is in use by another process)"
            )
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or 30.0
        h, w = cap.get(cv2.CAP_PROP_FRAME_HEIGHT), cap.get(cv2.CAP_PROP_FRAME_WIDTH)
        self.size = (int(h), int(w)) if h and w else None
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


def merged(
    sources: list[Source], first_end: bool = False
) -> Iterator[tuple[str, float, np.ndarray]]:
    """Every source's frames in time order, as ``(name, t, frame)``, frames of one instant in the
    order of ``sources``, until every source ended, or with ``first_end`` until the first one
    ended (its :attr:`Source.ended` is then set; the frames yielded are those at or before its
    last one).

    A live source that ends (a camera unplugged, a stream closed) raises :class:`SourceError`; a
    file that ends is the end of its stream."""
    t0 = time.monotonic()
    for s in sources:
        s.start(t0)
    heads: dict[str, Any] = {}
    ended: set[str] = set()
    by_name = {s.name: s for s in sources}
    order = {name: i for i, name in enumerate(by_name)}
    last = -math.inf  # the latest frame time yielded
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
                s.ended = True
                if first_end:  # and the other streams' frames of its last instant
                    for n in sorted(heads, key=lambda n: (heads[n][0], order[n])):
                        t, frame = heads[n]
                        if t <= last + TIE:
                            yield n, t, frame
                    return
                ended.add(name)
            else:
                heads[name] = item
        if not heads:
            return
        name = min(heads, key=lambda n: (heads[n][0], order[n]))
        t, frame = heads.pop(name)
        last = t
        yield name, t, frame


def check_sources(specs: dict[str, str], stall_s: float | None = None) -> None:
    """What :func:`open_sources` refuses before opening anything (``predict --live`` calls it
    before its model loads): a stall time that is not finite and above 0, one source twice."""
    if stall_s is not None:
        check_seconds(stall_s, "--stall-seconds")
    named: dict[str, str] = {}
    for name, spec in specs.items():
        ident = source_identity(str(spec))
        if ident in named:
            raise UserError(
                f"{named[ident]} and {name} are one source ({spec}): each name needs a camera, "
                "device or file of its own"
            )
        named[ident] = name


def open_sources(specs: dict[str, str], pace: bool, stall_s: float | None = None) -> list[Source]:
    """Open every source (name -> spec) or close those opened and raise for the first that fails.

    Before any is opened, ``stall_s`` must be a finite number of seconds above 0 and no camera,
    device or file may be given twice (under two names a file would be stored twice as two
    streams, and a device read by two readers at once)."""
    check_sources(specs, stall_s)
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
    """What one recorded episode holds, per stream: the frames written, seconds, the mean rate and
    the frames that look dropped (a gap over 1.5 nominal frame periods); ``note`` says how the
    episode was cut short or trimmed, where it was."""

    episode: int
    task: str
    streams: dict[str, dict[str, float]] = field(default_factory=dict)
    note: str = ""

    def line(self) -> str:
        parts = [
            f"{k} {int(s['frames'])} frames, {s['rate']:.1f}/s of {s['nominal']:.0f}, "
            f"{int(s['dropped'])} dropped"
            for k, s in self.streams.items()
        ]
        note = f"; {self.note}" if self.note else ""
        return f"episode {self.episode} ({self.task!r}): " + "; ".join(parts) + note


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


def _covered(t: float, latest: dict[str, float], period: dict[str, float]) -> bool:
    """Whether every stream in ``period`` but the camera has a frame (its latest, ``latest``) that
    reaches time ``t``: a frame covers its time up to one of its frame periods later."""
    return all(n in latest and latest[n] + p > t - TIE for n, p in period.items())


class _Episode:
    """The episode being recorded, from ``start`` (a camera frame every other stream covers) on.

    A frame of one stream covers its time up to one of its frame periods later. It is written once
    every other stream covers its time (until then it is held), so when the episode ends the
    frames that some stream never reached are still held and are cut: every stream of a recorded
    episode covers the same span. Frames held for longer than the lagging source's stall time are
    that source's stall (a file whose frame times leave a gap; a live source stalls in
    :meth:`Source.get` first). ``before`` holds the other streams' latest frame times before the
    start (the frames that cover it)."""

    def __init__(
        self,
        writer: Any,
        sources: list[Source],
        keys: dict[str, str],
        start: float,
        before: dict[str, float],
    ) -> None:
        self.writer, self.keys, self.start = writer, keys, start
        self.sources = {s.name: s for s in sources}
        self.period = {s.name: 1.0 / s.fps for s in sources}
        self.last = dict(before)  # each stream's latest frame time
        self.held: dict[str, deque[tuple[float, np.ndarray]]] = {n: deque() for n in self.sources}
        self.written = dict.fromkeys(self.sources, 0)

    def _lagging(self, name: str) -> tuple[str, float]:
        """The stream other than ``name`` that reaches least far, and how far it reaches (-inf
        before its first frame)."""
        reach = {
            o: self.last[o] + self.period[o] if o in self.last else -math.inf
            for o in self.sources
            if o != name
        }
        if not reach:  # one stream: nothing to wait for
            return name, math.inf
        other = min(reach, key=lambda o: reach[o])
        return other, reach[other]

    def add(self, name: str, t: float, frame: np.ndarray) -> None:
        self.held[name].append((t, frame))
        self.last[name] = max(t, self.last.get(name, t))
        for n, q in self.held.items():
            other, reach = self._lagging(n)
            while q and q[0][0] < reach:
                self._write(n, *q.popleft())
            since = self.last.get(other, self.start)
            if q and q[-1][0] - since > self.sources[other].stall_s:
                s = self.sources[other]
                raise SourceError(
                    f"{other} source {s.spec} stalled: no frame for {q[-1][0] - since:.1f} s of "
                    f"the {n} stream's time (after {s.frames} frames)"
                )

    def _write(self, name: str, t: float, frame: np.ndarray) -> None:
        self.writer.add(self.keys[name], t - self.start, frame)
        self.written[name] += 1

    def end(self) -> float:
        """Where the common span ends: the first stream to end, plus one of its frame periods."""
        return min(self.last[n] + self.period[n] for n in self.sources)

    def short(self) -> list[str]:
        """The streams with under two frames in the common span, which has no span of theirs
        then (the episode is dropped)."""
        end = self.end()
        return [n for n, q in self.held.items() if self.written[n] + sum(t < end for t, _ in q) < 2]

    def finish(self) -> dict[str, int]:
        """Write the held frames inside the common span; returns the frames cut, per stream."""
        end = self.end()
        cut = {}
        for n, q in self.held.items():
            while q and q[0][0] < end:
                self._write(n, *q.popleft())
            cut[n] = len(q)
            q.clear()
        return cut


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
    (appended to one that is there, at the same frame rates, sizes and codec). ``vision`` and
    ``touch`` map camera names to sources (``{"cam": "0"}``, ``{"gel": "/dev/video2"}``), each a
    source of its own; the keys are ``observation.images.<name>``, the first vision camera the
    primary one. An episode starts at a camera frame once every stream has sent a frame, and ends
    after ``episode_seconds`` of the primary stream (finite, above 0), on Enter at a terminal, or
    when any stream ends or stalls, which ends the recording. Every episode is cut to the span all
    its streams cover, or dropped where one has no frame in it; its report says which. Ctrl-C
    drops the episode in progress and keeps the ones before it."""
    from convitac.data.formats.lerobot_writer import LeRobotWriter

    if not task.strip():
        raise UserError(f"--task must name the episodes' task, got {task!r}")
    if episode_seconds is not None:
        check_seconds(episode_seconds, "--episode-seconds")
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {episodes}")
    names = {**vision, **touch}
    if len(names) != len(vision) + len(touch):
        raise UserError(f"source names must differ, got {list(vision)} and {list(touch)}")
    sources = open_sources(names, pace, stall_s)
    keys = {n: f"observation.images.{n}" for n in names}
    fps = {keys[s.name]: s.fps for s in sources}
    sizes = {keys[s.name]: s.size for s in sources if s.size}
    reports: list[EpisodeReport] = []
    try:
        writer = LeRobotWriter(root, list(keys.values()), fps, codec, sizes)
        if episode_seconds is None and not sys.stdin.isatty():
            print(
                "note: no --episode-seconds and no terminal: an episode ends when a source ends",
                file=sys.stderr,
            )
        try:
            _record_episodes(
                writer, sources, keys, next(iter(vision)), task, episodes, episode_seconds,
                reports, say,
            )  # fmt: skip
        except KeyboardInterrupt:
            writer.abort()
            say(
                f"interrupted: the episode in progress was dropped; {writer.num_episodes} kept "
                f"in {root}"
            )
        except BaseException:
            writer.abort()
            raise
    finally:
        for s in sources:
            s.close()
    return reports


def _record_episodes(
    writer: Any,
    sources: list[Source],
    keys: dict[str, str],
    primary: str,
    task: str,
    episodes: int,
    episode_seconds: float | None,
    reports: list[EpisodeReport],
    say: Callable[[str], None],
) -> None:
    """:func:`record`'s episodes, each report appended to ``reports`` as it is committed.

    An episode starts at a camera frame that every other stream covers (a frame of its own
    at most one frame period before). The camera comes last among frames of one instant, so the
    tactile frames of the instant an episode starts at are already there: ``between`` keeps each
    stream's latest frame outside an episode, and the one at the start's instant goes into it."""
    stream = merged(sorted(sources, key=lambda s: s.name == primary), first_end=True)
    others = {s.name: 1.0 / s.fps for s in sources if s.name != primary}
    latest: dict[str, float] = {}  # each other stream's latest frame time
    between: dict[str, tuple[float, np.ndarray]] = {}
    pending: tuple[str, float, np.ndarray] | None = None
    while len(reports) < episodes:  # a dropped episode is recorded again
        ep: _Episode | None = None
        why = ""  # a stream that ended or stalled: the end of the recording
        failure: SourceError | None = None
        try:
            while True:
                item = pending or next(stream, None)
                pending = None
                if item is None:
                    why = "; ".join(
                        f"the {s.name} source {s.spec} ended" for s in sources if s.ended
                    )
                    break
                name, t, frame = item
                if name != primary:
                    latest[name] = t
                if ep is None:
                    if name != primary:
                        between[name] = (t, frame)
                        continue
                    if not _covered(t, latest, others):
                        continue  # a camera frame some stream has no frame for
                    writer.begin(task)
                    ep = _Episode(writer, sources, keys, t, latest)
                    for n, (tn, fn) in between.items():
                        if tn >= t - TIE:  # the start's instant
                            ep.add(n, tn, fn)
                    between.clear()
                if episode_seconds is not None and t - ep.start >= episode_seconds:
                    if name == primary:
                        pending = item  # this frame starts the next episode
                        break
                    between[name] = (t, frame)
                    continue
                ep.add(name, t, frame)
                if name == primary and _key_pressed():
                    break
        except SourceError as e:
            failure, why = e, str(e)
        if ep is not None:
            report = _commit_episode(ep, writer, task, episode_seconds, why, say)
            if report is not None:
                reports.append(report)
        if failure is not None:
            kept = f" ({len(reports)} episode(s) recorded into {writer.root})" if reports else ""
            raise SourceError(f"{failure}{kept}") from None
        if why:
            if not reports:
                raise UserError(f"no episode was recorded: {why}")
            if len(reports) < episodes:
                say(f"the recording ended early ({why}): {len(reports)} of {episodes} episode(s)")
            return


def _commit_episode(
    ep: _Episode,
    writer: Any,
    task: str,
    episode_seconds: float | None,
    why: str,
    say: Callable[[str], None],
) -> EpisodeReport | None:
    """Cut the episode to its common span and commit it, or drop it where a stream has no frame in
    that span; its report (``None`` for a dropped one), said."""
    short = ep.short()
    if short:
        writer.abort()
        cause = f" ({why})" if why else ""
        say(
            f"episode {writer.num_episodes} dropped: under 2 frames of {', '.join(short)} in the "
            f"span every stream covers{cause}"
        )
        return None
    cut = ep.finish()
    summary = writer.end()
    span = ep.end() - ep.start
    notes = []
    if why and (episode_seconds is None or span < episode_seconds - 1e-6):
        of = f" of {episode_seconds:g}" if episode_seconds is not None else ""
        notes.append(f"cut to {span:.2f} s{of} where {why}")
    left = ", ".join(f"{k} {n} frame(s)" for n, k in cut.items() if k)
    if left:
        notes.append(f"{left} past the span every stream covers ({span:.2f} s) left out")
    report = EpisodeReport(summary["episode"], task, note="; ".join(notes))
    for n, key in ep.keys.items():
        report.streams[n] = stream_report(summary["streams"][key], ep.sources[n].fps)
    say(report.line())
    return report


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
            self.path.parent.mkdir(parents=True, exist_ok=True)  # as --out: its folder is made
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
