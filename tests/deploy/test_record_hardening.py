"""`convitac record` holds what it says: every episode is cut to the span all its streams cover
(a stream that ends or stalls ends the recording), an append keeps each key's rate, size and
codec, and values that make no recording are refused before anything is opened or written."""

import json
import re
from fractions import Fraction

import numpy as np
import pytest

from convitac.cli import main
from convitac.data.formats.lerobot import read_layout, video_times
from convitac.deploy.live import predict_live
from convitac.errors import UserError
from tests.deploy.test_live import (
    CAM,
    GEL,
    decoded,
    mark,
    number_of,
    record_args,
    verify_args,
    videos,
)

CLOCK = 90_000


def clip(path, fps, n=None, times=None, size=32):
    """A lossless mp4 of numbered frames (frame k carries k) at ``fps``, or at the given
    ``times`` (seconds; a gap in them is a gap in the file)."""
    import av

    times = list(np.arange(n) / fps) if times is None else list(times)
    rng = np.random.default_rng(len(times))
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = size, size, "yuv444p"
        stream.options = {"crf": "0", "preset": "veryfast"}
        stream.codec_context.time_base = Fraction(1, CLOCK)
        for k, t in enumerate(times):
            img = rng.integers(60, 200, (size, size, 3), dtype=np.uint8)
            frame = av.VideoFrame.from_ndarray(mark(img, k), format="rgb24")
            frame.pts, frame.time_base = round(t * CLOCK), Fraction(1, CLOCK)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def episode_lines(text):
    """Per episode line of the report: {stream: frames}."""
    return [
        {k: int(v) for k, v in re.findall(r"(\w+) (\d+) frames", line)}
        for line in text.splitlines()
        if line.startswith("episode ") and " dropped: " not in line
    ]


def spans(ep):
    """Each key's (frames, where its coverage ends: last frame + one period) in an episode."""
    out = {}
    for key, fps in ((CAM, 30), (GEL, 60)):
        t = video_times(ep.videos[key][0])
        out[key] = (len(t), float(t[-1]) + 1 / fps)
    return out


# ---- a stream that ends or leaves a gap ----------------------------------------------------
def test_a_short_tactile_file_ends_the_recording_and_its_episode_is_cut_to_both(tmp_path, capsys):
    cam = clip(tmp_path / "long_cam.mp4", 30, n=36)  # 1.2 s
    gel = clip(tmp_path / "gel.mp4", 60, n=30)  # 0.5 s
    out = tmp_path / "ds"
    args = record_args(out, cam, gel, "--episodes", "4", "--episode-seconds", "0.3", "--no-pace")
    assert main(args) == 0
    text = capsys.readouterr().out
    assert f"cut to 0.20 s of 0.3 where the gel source {gel} ended" in text
    assert f"the recording ended early (the gel source {gel} ended): 2 of 4 episode(s)" in text
    layout = read_layout(str(out))
    assert len(layout.episodes) == 2
    reported = episode_lines(text)
    for ep, said in zip(layout.episodes, reported, strict=True):
        (n_cam, cam_end), (n_gel, gel_end) = spans(ep).values()
        assert abs(cam_end - gel_end) < 1e-3  # both streams cover the same span
        assert said == {"cam": n_cam, "gel": n_gel}  # the counts are the frames written
    assert [spans(ep)[CAM][0] for ep in layout.episodes] == [9, 6]
    assert [spans(ep)[GEL][0] for ep in layout.episodes] == [18, 12]
    last = layout.episodes[1]
    assert [number_of(f) for f in decoded(last.videos[CAM][0])] == list(range(9, 15))
    assert [number_of(f) for f in decoded(last.videos[GEL][0])] == list(range(18, 30))
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["total_frames"] == 15
    assert main(verify_args(out)) == 0


def test_an_episode_without_two_frames_of_each_stream_is_dropped_and_said(tmp_path, capsys):
    cam = clip(tmp_path / "cam.mp4", 30, n=36)
    gel = clip(tmp_path / "gel.mp4", 60, n=19)  # its last frame is the second episode's first
    out = tmp_path / "ds"
    args = record_args(out, cam, gel, "--episodes", "3", "--episode-seconds", "0.3", "--no-pace")
    assert main(args) == 0
    text = capsys.readouterr().out
    assert (
        "episode 1 dropped: under 2 frames of cam, gel in the span every stream covers "
        f"(the gel source {gel} ended)" in text
    )
    assert "1 of 3 episode(s)" in text
    assert len(read_layout(str(out)).episodes) == 1
    assert sorted(p.name for p in (out / "videos" / GEL / "chunk-000").iterdir()) == [
        "file-000.mp4"
    ]
    assert main(verify_args(out)) == 0


def test_a_gap_at_an_episodes_end_cuts_the_other_streams_frames_past_it(tmp_path, capsys):
    cam = clip(tmp_path / "cam.mp4", 30, n=36)
    # 60 fps to 0.2 s, nothing until 0.45 s, then 60 fps again to 1.2 s
    gel_times = [*(np.arange(13) / 60), *(np.arange(27, 72) / 60)]
    gel = clip(tmp_path / "gel.mp4", 60, times=gel_times)
    out = tmp_path / "ds"
    args = record_args(out, cam, gel, "--episodes", "2", "--episode-seconds", "0.3", "--no-pace")
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "2 cam frame(s) past the span every stream covers (0.22 s) left out" in text
    first, second = read_layout(str(out)).episodes
    assert spans(first)[CAM][0] == 7 and spans(first)[GEL][0] == 13
    assert abs(spans(first)[CAM][1] - spans(first)[GEL][1]) < 0.02  # within a tactile period
    # the next episode starts at the first camera frame the tactile stream covers again (0.467 s)
    assert [number_of(f) for f in decoded(second.videos[CAM][0])] == list(range(14, 23))
    assert [number_of(f) for f in decoded(second.videos[GEL][0])] == list(range(14, 32))


def test_a_stall_ends_the_recording_and_keeps_the_episode_cut_where_it_stalled(
    tmp_path, capsys, monkeypatch
):
    import convitac.deploy.live as live

    class Stalls(live.Source):
        """The tactile file's first 24 frames (0.4 s at 60 fps), then no frame at all."""

        def _frames(self):
            for i, item in enumerate(super()._frames()):
                if i == 24:
                    self._stop.wait()
                    return
                yield item

    opened = live.Source
    monkeypatch.setattr(
        live, "Source", lambda spec, name, *a: (Stalls if name == "gel" else opened)(spec, name, *a)
    )
    cam = clip(tmp_path / "cam.mp4", 30, n=36)
    gel = clip(tmp_path / "gel.mp4", 60, n=72)
    out = tmp_path / "ds"
    args = record_args(out, cam, gel, "--episodes", "4", "--episode-seconds", "0.3",
                       "--stall-seconds", "0.3", "--no-pace")  # fmt: skip
    assert main(args) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert f"gel source {gel} stalled: no frame for 0.3 s" in err
    assert f"(2 episode(s) recorded into {out})" in err
    assert f"cut to 0.10 s of 0.3 where gel source {gel} stalled" in captured.out
    first, second = read_layout(str(out)).episodes
    assert spans(second)[CAM][0] == 3 and spans(second)[GEL][0] == 6
    assert abs(spans(second)[CAM][1] - spans(second)[GEL][1]) < 1e-3
    assert main(verify_args(out)) == 0


# ---- appending -----------------------------------------------------------------------------
@pytest.mark.parametrize(("before", "after"), [(60, 30), (30, 60)])
def test_an_append_at_another_tactile_rate_is_refused_naming_both(tmp_path, capsys, before, after):
    out = tmp_path / "ds"
    cam = clip(tmp_path / "cam.mp4", 30, n=12)
    first = clip(tmp_path / "first.mp4", before, n=12 * before // 30)
    assert main(record_args(out, cam, first, "--no-pace")) == 0
    info = (out / "meta" / "info.json").read_bytes()
    capsys.readouterr()
    second = clip(tmp_path / "second.mp4", after, n=12 * after // 30)
    assert main(record_args(out, cam, second, "--no-pace")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert f"{GEL} at {before} fps, this source at {after} fps" in err
    assert (out / "meta" / "info.json").read_bytes() == info  # video.fps of the key is kept
    assert len(read_layout(str(out)).episodes) == 1


def test_an_append_of_another_size_or_codec_is_refused_naming_both(tmp_path, capsys):
    cam, gel = videos(tmp_path, n_cam=12)
    out = tmp_path / "ds"
    assert main(record_args(out, cam, gel, "--no-pace")) == 0
    files = sorted(p.relative_to(out) for p in out.rglob("*"))
    info = (out / "meta" / "info.json").read_bytes()
    capsys.readouterr()
    big = clip(tmp_path / "big.mp4", 60, n=24, size=48)
    assert main(record_args(out, cam, big, "--no-pace")) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert f"holds {GEL} at 32x32, this source at 48x48 (width x height)" in err
    assert main(record_args(out, cam, gel, "--no-pace", "--codec", "av1")) == 2
    err = capsys.readouterr().err.strip()
    assert f"{CAM} in h264, this recording in av1 (--codec)" in err
    assert f"{GEL} in h264, this recording in av1" in err
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == files  # nothing left behind
    assert (out / "meta" / "info.json").read_bytes() == info


# ---- refused before anything is opened or written ------------------------------------------
@pytest.mark.parametrize(
    ("option", "value"),
    [("--episode-seconds", "0"), ("--episode-seconds", "nan"), ("--episode-seconds", "-1"),
     ("--episode-seconds", "inf"), ("--stall-seconds", "-1"), ("--stall-seconds", "nan"),
     ("--stall-seconds", "0"), ("--task", ""), ("--task", "  ")],
)  # fmt: skip
def test_record_refuses_values_that_make_no_recording_at_parse_time(
    tmp_path, capsys, option, value
):
    out = tmp_path / "ds"
    with pytest.raises(SystemExit) as e:
        main(record_args(out, tmp_path / "cam.mp4", tmp_path / "gel.mp4", option, value))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err
    assert f"error: argument {option}: " in err and repr(value) in err
    assert not out.exists()


def test_predict_live_refuses_a_stall_time_that_is_not_above_zero(tmp_path, capsys):
    for value in ("-1", "nan", "0"):
        with pytest.raises(SystemExit) as e:
            main(["predict", str(tmp_path / "model"), "--live", "--vision-source", "a.mp4",
                  "--touch-source", "b.mp4", "--stall-seconds", value])  # fmt: skip
        err = capsys.readouterr().err
        assert e.value.code == 2 and "argument --stall-seconds: " in err and repr(value) in err
    with pytest.raises(UserError, match=r"--stall-seconds must be a finite number of seconds > 0"):
        predict_live(object(), "a.mp4", "b.mp4", stall_s=-1.0)


def test_one_source_under_two_names_is_refused(tmp_path, capsys):
    cam, gel = videos(tmp_path, n_cam=12)
    link = tmp_path / "link.mp4"
    link.symlink_to(cam)
    out = tmp_path / "ds"
    for vision, touch, names in (
        (cam, cam, "cam and gel"),
        (cam, link, "cam and gel"),  # another path to the same file
        ("0", "/dev/video0", "cam and gel"),  # a camera index and its device
        (cam, f"left={gel},right={gel}", "left and right"),
    ):
        assert main(record_args(out, vision, touch, "--no-pace")) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and "\n" not in err
        assert f"{names} are one source" in err
        assert not out.exists()
    with pytest.raises(UserError, match="vision and touch are one source"):
        predict_live(object(), str(cam), str(link), out=tmp_path / "p.jsonl")
    assert not (tmp_path / "p.jsonl").exists()
