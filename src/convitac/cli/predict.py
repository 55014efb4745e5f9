"""``convitac export`` and ``predict``: write a trained model for use, and use it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from convitac.cli.options import Commands, positive_int
from convitac.config import Config
from convitac.errors import UserError


def cmd_export(args: argparse.Namespace, cfg: Config) -> int:
    import shutil

    from convitac.engine.checkpoint import export_model, load_model_and_spec
    from convitac.engine.saved import model_path

    src = model_path(Path(args.checkpoint))
    model, spec = load_model_and_spec(src)
    out = Path(args.out) if args.out else (src if src.is_dir() else src.parent / "export")
    if not (out.resolve() == src.resolve()):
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


def cmd_predict(args: argparse.Namespace, cfg: Config) -> int:
    import torch

    from convitac.deploy.predict import (
        Predictor,
        predict_videos,
        read_manifest,
        timed,
        write_predictions,
    )
    from convitac.engine.evaluate import accuracy_and_macro_f1, confusion_matrix, format_confusion

    predictor = Predictor.from_pretrained(
        args.model, runtime=args.runtime, precision=args.precision
    )
    print(f"runtime {predictor.runtime}, {predictor.precision}", file=sys.stderr)
    forms = [
        bool(args.vision or args.touch),
        bool(args.manifest),
        bool(args.vision_video or args.touch_video),
    ]
    if sum(forms) != 1:
        raise UserError(
            "give exactly one input: --vision/--touch frames, --manifest CSV, or "
            "--vision-video/--touch-video"
        )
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
    print(f"{'input':<28} {'class':<16} {'prob':>6}  top-{args.top_k}")
    for p in preds[: args.show]:
        where = ", ".join(f"{k}={v}" for k, v in p.source.items())[:28]
        top = ", ".join(f"{n} {q:.2f}" for n, q in p.top)
        print(f"{where:<28} {p.name:<16} {p.probability:>6.3f}  {top}")
    if len(preds) > args.show:
        print(f"... {len(preds) - args.show} more")
    print(
        f"{len(preds)} prediction(s) in {seconds:.2f} s ({len(preds) / max(seconds, 1e-9):.1f}/s, decoding included)"
    )
    known = [(p.label, g) for p, g in zip(preds, gold, strict=False) if g is not None]
    if known:
        pred_labels, true_labels = torch.tensor(known).T
        cm = confusion_matrix(pred_labels, true_labels, len(predictor.class_names))
        acc, _ = accuracy_and_macro_f1(cm)
        print(f"accuracy {acc:.3f} on {len(known)} labelled input(s); confusion (rows = true):")
        print(format_confusion(cm.tolist(), predictor.class_names))
    if args.out:
        print(f"wrote {written}")
    return 0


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
    p.add_argument("--show", type=int, default=20, help="rows printed on stdout")
    p.add_argument("--out", default=None, help="write every prediction to FILE.csv or FILE.jsonl")
