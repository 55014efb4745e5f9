"""``convitac export`` and ``predict``: write a trained model for use, and use it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from convitac.cli.options import Commands, count_int, positive_int
from convitac.config import Config
from convitac.errors import UserError


def cmd_export(args: argparse.Namespace, cfg: Config) -> int:
    import shutil

    from convitac.engine.checkpoint import export_model, load_model_and_spec
    from convitac.engine.saved import model_path

    src = model_path(Path(args.checkpoint))
    out = Path(args.out) if args.out else (src if src.is_dir() else src.parent / "export")
    onto_itself = out.resolve() == src.resolve()
    if onto_itself and args.format == "safetensors":  # it would say "exported" and write nothing
        given = f" --out {args.out}" if args.out else ""
        raise UserError(
            f"export {args.checkpoint}{given}: {out} is the export being read, so there is "
            "nothing to write; give --out another directory (a copy), or --format onnx to add "
            "model.onnx beside it"
        )
    model, spec = load_model_and_spec(src)
    if not onto_itself:
        export_model(model, spec, out)
        if src.is_dir() and (src / "README.md").is_file():
            shutil.copyfile(src / "README.md", out / "README.md")  # the model card travels too
    if args.format == "onnx":
        from convitac.deploy.onnx import export_onnx, onnx_parity

        path = export_onnx(model, spec, out / "model.onnx")
        diff = onnx_parity(model, path)
        print(
            f"exported {path} (dynamic batch); onnxruntime vs PyTorch max |logit diff| {diff:.2e}"
        )
    else:
        print(f"exported {out / 'model.safetensors'} and {out / 'config.json'}")
    return 0


def _predictor(args: argparse.Namespace) -> Any:
    """The model under the runtime asked for. ONNX Runtime (``--runtime onnxruntime``, or
    ``auto`` where the export holds ``model.onnx``) loads without importing torch."""
    from convitac.deploy.runtime import OnnxPredictor, uses_onnxruntime

    if uses_onnxruntime(args.model, args.runtime, args.precision):
        return OnnxPredictor.from_pretrained(args.model, args.precision)
    from convitac.deploy.predict import Predictor

    return Predictor.from_pretrained(args.model, runtime=args.runtime, precision=args.precision)


def cmd_predict(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.deploy.inputs import predict_videos, read_manifest, score
    from convitac.deploy.runtime import timed, write_predictions

    forms = [
        bool(args.vision or args.touch),
        bool(args.manifest),
        bool(args.vision_video or args.touch_video),
        bool(args.live or args.vision_source or args.touch_source),
    ]
    if sum(forms) != 1:
        raise UserError(
            "give exactly one input: --vision/--touch frames, --manifest CSV, "
            "--vision-video/--touch-video, or --live --vision-source S --touch-source S"
        )
    if args.labels and not forms[2]:  # before the model loads: nothing would read the file
        named = ["--vision/--touch frames", "--manifest (its label column)", "", "--live"]
        raise UserError(
            f"--labels {args.labels} goes with --vision-video/--touch-video (per-frame labels "
            f"of the videos); with {named[forms.index(True)]} it would be ignored"
        )
    if args.video and not forms[3]:
        raise UserError(f"--video {args.video} writes the live view: it goes with --live")
    if forms[3] and args.vision_source and args.touch_source:
        from convitac.deploy.live import check_sources

        check_sources(
            {"--vision-source": args.vision_source, "--touch-source": args.touch_source},
            args.stall_seconds,
        )
    predictor = _predictor(args)
    print(f"runtime {predictor.runtime}, {predictor.precision}", file=sys.stderr)
    if forms[3]:
        return _predict_live(args, predictor)
    gold: list[int | None] = []
    if forms[0]:
        if not (args.vision and args.touch):
            raise UserError("--vision and --touch go together (one sample's frames)")
        pred, seconds = timed(predictor, args.vision, args.touch, args.top_k)
        pred.source = {"vision": ";".join(args.vision), "touch": ";".join(args.touch)}
        preds = [pred]
    elif forms[1]:

        def manifest() -> tuple[list[Any], list[Any]]:
            rows, v, t = read_manifest(Path(args.manifest), predictor, args.map_classes)
            return rows, predictor.predict_batch(v, t, args.top_k)

        (rows, preds), seconds = timed(manifest)
        for p, r in zip(preds, rows, strict=True):
            p.source = {"row": r["row"]}
        gold = [r["label"] for r in rows]
    else:
        if not (args.vision_video and args.touch_video):
            raise UserError("--vision-video and --touch-video go together")
        labels = Path(args.labels) if args.labels else None
        (preds, gold), seconds = timed(
            predict_videos,
            predictor,
            Path(args.vision_video),
            Path(args.touch_video),
            args.stride,
            args.pair,
            args.top_k,
            labels,
        )
    for p, g in zip(preds, gold, strict=False):
        if g is not None:
            p.source["true"] = (
                predictor.class_names[g] if 0 <= g < len(predictor.class_names) else g
            )
    if args.out:  # written before anything is printed: a closed pipe cannot lose it
        written = write_predictions(preds, Path(args.out))
    shown = preds[: args.show]
    inputs = [", ".join(f"{k}={v}" for k, v in p.source.items()) for p in shown]
    width = max([len("input"), *map(len, inputs)])  # whole: a cut name may name another input
    print(f"{'input':<{width}} {'class':<16} {'prob':>6}  top-{args.top_k}")
    for p, where in zip(shown, inputs, strict=True):
        top = ", ".join(f"{n} {q:.2f}" for n, q in p.top)
        print(f"{where:<{width}} {p.name:<16} {p.probability:>6.3f}  {top}")
    if len(preds) > args.show:
        print(f"... {len(preds) - args.show} more")
    print(
        f"{len(preds)} prediction(s) in {seconds:.2f} s ({len(preds) / max(seconds, 1e-9):.1f}/s, decoding included)"
    )
    scored = score(preds, gold, predictor.class_names)
    if scored is not None:
        acc, n, table = scored
        print(f"accuracy {acc:.3f} on {n} labelled input(s); confusion (rows = true):")
        print(table)
    if args.out:
        print(f"wrote {written}")
    return 0


def _named(text: str | None, default: str, option: str) -> dict[str, str]:
    """``--touch-source A,B`` or ``left=A,right=B`` -> {name: source}; unnamed sources are called
    ``default`` (``default_left``, ``default_right`` for two)."""
    if not text:
        raise UserError(f"{option} is needed (a camera index, device path, video file or URL)")
    parts = [x.strip() for x in text.split(",") if x.strip()]
    if len(parts) > 2:
        raise UserError(f"{option} takes one source or two (A,B), got {len(parts)}: {text}")
    out: dict[str, str] = {}
    for i, part in enumerate(parts):
        name, sep, spec = part.partition("=")
        if not sep or "://" in name:
            name, spec = (default if len(parts) == 1 else f"{default}_{('left', 'right')[i]}"), part
        if not name.replace("_", "").replace("-", "").isalnum():
            raise UserError(f"{option}: source name {name!r} must be letters, digits, _ or -")
        if name in out:
            raise UserError(f"{option}: the name {name!r} is given twice")
        out[name] = spec
    return out


def _predict_live(args: argparse.Namespace, predictor: Any) -> int:
    from convitac.deploy.live import predict_live

    if not (args.live and args.vision_source and args.touch_source):
        raise UserError("--live takes --vision-source S and --touch-source S (both)")
    if args.out and not str(args.out).endswith(".jsonl"):
        raise UserError(f"predict --live --out writes JSON lines: give FILE.jsonl, got {args.out}")
    summary = predict_live(
        predictor,
        args.vision_source,
        args.touch_source,
        stride=args.stride,
        top_k=args.top_k,
        out=args.out,
        video=args.video,
        show=args.show_window,
        pace=not args.no_pace,
        stall_s=args.stall_seconds,
    )
    lat = summary["latency_ms_median"]
    print(
        f"{'interrupted: ' if summary['interrupted'] else ''}{summary['predictions']} "
        f"prediction(s) from {summary['vision_frames']} camera and {summary['touch_frames']} "
        f"tactile frames in {summary['seconds']:.1f} s"
        + (f", median latency {lat:.1f} ms" if lat is not None else ""),
        file=sys.stderr,
    )
    return 0


def cmd_record(args: argparse.Namespace, cfg: Config) -> int:
    from convitac.deploy.live import record

    vision = _named(args.vision_source, "cam", "--vision-source")
    touch = _named(args.touch_source, "gel", "--touch-source")
    if len(vision) != 1:
        raise UserError("--vision-source takes one camera")
    reports = record(
        args.out,
        vision,
        touch,
        args.task,
        episodes=args.episodes,
        episode_seconds=args.episode_seconds,
        codec=args.codec,
        pace=not args.no_pace,
        stall_s=args.stall_seconds,
    )
    keys = [f"observation.images.{n}" for n in (*vision, *touch)]
    print(
        f"{len(reports)} episode(s) recorded into {args.out}; train on it with: convitac train "
        f"--data.dataset lerobot --data.root {args.out} --data.vision_key {keys[0]} "
        f"--data.touch_key {','.join(keys[1:])}"
    )
    return 0


def _seconds(hint: str = "") -> Any:
    """An argparse type: a finite number of seconds above 0 (else a usage error naming the value
    and, where given, ``hint``: what to do instead)."""

    def seconds(text: str) -> float:
        from convitac.deploy.live import check_seconds

        try:
            return check_seconds(float(text), "")
        except ValueError:  # float()'s and check_seconds' (a UserError is a ValueError)
            raise argparse.ArgumentTypeError(
                f"expected a finite number of seconds > 0, got {text!r}{hint}"
            ) from None

    return seconds


def _task(text: str) -> str:
    """An argparse type: a task string that is not empty or blank."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected the episodes' task, e.g. 'wood', got {text!r}")
    return text


def _live_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-pace",
        action="store_true",
        help="read video-file sources as fast as possible (default: at their own frame rate)",
    )
    p.add_argument(
        "--stall-seconds",
        type=_seconds(),
        default=None,
        help="a source without a frame this long has stalled (default: 10 frame periods, >= 2 s)",
    )


def register(cmds: Commands) -> None:
    command = cmds.add
    p = command(
        "export",
        "write model.safetensors + config.json (and model.onnx with --format onnx)",
        cmd_export,
    )
    p.add_argument("checkpoint", help="a run directory, best.ckpt or an export directory")
    p.add_argument("--out", default=None, help="export directory (default: the run's export/)")
    p.add_argument("--format", choices=["safetensors", "onnx"], default="safetensors")
    p = command(
        "predict",
        "predict with a trained model on frames, a manifest, or a camera + tactile video pair",
        cmd_predict,
    )
    p.add_argument("model", help="a run directory, best.ckpt or an export directory")
    p.add_argument("--vision", nargs="+", default=None, help="one sample's camera frames")
    p.add_argument("--touch", nargs="+", default=None, help="one sample's tactile frames")
    p.add_argument(
        "--manifest", default=None, help="a folder-format manifest.csv (labels optional)"
    )
    p.add_argument("--vision-video", default=None, help="camera video (mp4, ...)")
    p.add_argument("--touch-video", default=None, help="tactile video")
    p.add_argument(
        "--labels", default=None, help="per-frame labels CSV for the videos (frame, TASK)"
    )
    p.add_argument("--stride", type=positive_int, default=1, help="frames between video windows")
    p.add_argument("--pair", default="index", help="pair video frames by 'index' or 'time'")
    p.add_argument(
        "--runtime",
        choices=["auto", "torch", "onnxruntime"],
        default="auto",
        help="auto: ONNX Runtime where the export holds model.onnx (convitac export --format "
        "onnx), else torch",
    )
    p.add_argument(
        "--precision",
        choices=["fp32", "bf16", "int8"],
        default="fp32",
        help="bf16: torch autocast; int8: dynamic quantisation of the linear layers (docs: "
        "measured cost)",
    )
    p.add_argument("--top-k", type=positive_int, default=3)
    p.add_argument(
        "--map-classes",
        action="store_true",
        help="map a labelled manifest's classes onto the model's by name when they are declared "
        "in another order (else that is an error)",
    )
    p.add_argument("--show", type=count_int, default=20, help="rows printed on stdout")
    g = p.add_argument_group("live options (predict --live)")
    g.add_argument(
        "--live", action="store_true", help="predict on live sources, one JSON line each"
    )
    g.add_argument(
        "--vision-source", default=None, help="camera index, device path, video file or URL"
    )
    g.add_argument("--touch-source", default=None, help="the tactile sensor's source")
    g.add_argument("--video", default=None, help="also write an annotated side-by-side OUT.mp4")
    g.add_argument(
        "--show-window", action="store_true", help="open a window (where a display exists)"
    )
    _live_options(g)  # type: ignore[arg-type]
    p.add_argument("--out", default=None, help="write every prediction to FILE.csv or FILE.jsonl")
    p = command(
        "record",
        "record a camera and tactile sensor(s) into a LeRobot v3.0 dataset (appends episodes)",
        cmd_record,
    )
    p.add_argument("--out", required=True, help="the dataset directory (new, or one to append to)")
    p.add_argument(
        "--vision-source",
        required=True,
        help="camera: index, device path, video file or URL "
        "(NAME=SOURCE names its key observation.images.NAME; default name cam)",
    )
    p.add_argument(
        "--touch-source",
        required=True,
        help="tactile sensor(s): SOURCE or A,B for two fingers "
        "(NAME=SOURCE; default names gel, or gel_left,gel_right)",
    )
    p.add_argument(
        "--task", required=True, type=_task, help="the episodes' task string, e.g. 'wood'"
    )
    p.add_argument("--episodes", type=positive_int, default=1)
    p.add_argument(
        "--episode-seconds",
        type=_seconds(" (leave the option out to end each episode on Enter or at a file's end)"),
        default=None,
        help="an episode's length in seconds of the camera stream (else: Enter, or the end of a "
        "file source)",
    )
    p.add_argument("--codec", choices=["h264", "av1"], default="h264")
    _live_options(p)
