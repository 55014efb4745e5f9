"""A contact sheet: one row per sample, vision frames then touch frames, labels on the left.

Where a sample's ``meta`` says where the contact is (the synthetic worlds), it is marked: a ring
at ``contact_px`` in every camera frame, and the outline of ``contact_mask`` on the last tactile
frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from convitac.config import TASKS

_LABEL_W = 150


def contact_sheet(
    dataset: Any,
    out: str | Path,
    num_samples: int = 8,
    scale: int = 2,
    material_names: tuple[str, ...] | None = None,
    mark_contact: bool = True,
) -> Path:
    """Write a PNG grid of ``num_samples`` evenly spaced samples of ``dataset``.

    Args:
        dataset: any dataset of the common schema.
        out: PNG path.
        num_samples: rows in the sheet.
        scale: integer upscaling of each frame (nearest neighbour).
        material_names: names to print for material ids.
        mark_contact: ring the contact pixel, outline the contact mask (when the meta has them).
    """
    n = len(dataset)
    if n == 0:
        raise ValueError("cannot draw a contact sheet of an empty dataset")
    picks = np.linspace(0, n - 1, min(num_samples, n)).round().astype(int)
    samples = [dataset[int(i)] for i in picks]
    h, w = samples[0]["vision"].shape[-2:]
    th, tw = samples[0]["touch"].shape[-2:]
    fh = max(h, th) * scale
    nv, nt = samples[0]["vision"].shape[0], samples[0]["touch"].shape[0]
    width = _LABEL_W + (nv * w + nt * tw) * scale + 8
    sheet = Image.new("RGB", (width, 16 + len(samples) * (fh + 4)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 2), "labels", fill=(0, 0, 0))
    draw.text((_LABEL_W, 2), f"vision x{nv}", fill=(0, 0, 0))
    draw.text((_LABEL_W + nv * w * scale + 8, 2), f"touch x{nt}", fill=(0, 0, 0))
    for r, s in enumerate(samples):
        y = 16 + r * (fh + 4)
        lines = [str(s["meta"].get("object_id", ""))]
        for t in TASKS:
            v = s["labels"][t]
            if t == "material" and material_names and 0 <= v < len(material_names):
                lines.append(f"{t}: {v} {material_names[v]}")
            else:
                lines.append(f"{t}: {v}")
        draw.multiline_text((4, y), "\n".join(lines), fill=(0, 0, 0), spacing=1)
        x = _LABEL_W
        meta = s["meta"]
        tips = np.asarray(meta.get("contact_px", []), dtype=np.float64).reshape(-1, 2)
        mask = meta.get("contact_mask")
        for mod, gap in (("vision", 8), ("touch", 0)):
            frames = np.asarray(s[mod])
            for k, frame in enumerate(frames):
                im = Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0)))
                im = im.resize((im.width * scale, im.height * scale), Image.Resampling.NEAREST)
                if mark_contact and mod == "vision" and len(tips):
                    cx, cy = tips[min(k, len(tips) - 1)] * scale
                    ImageDraw.Draw(im).ellipse(
                        (cx - 3 * scale, cy - 3 * scale, cx + 3 * scale, cy + 3 * scale),
                        outline=(255, 255, 255),
                    )
                if mark_contact and mod == "touch" and mask is not None and k == len(frames) - 1:
                    im = _outline(im, np.asarray(mask, dtype=bool), scale)
                sheet.paste(im, (x, y))
                x += im.width
            x += gap
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out


def _outline(im: Image.Image, mask: np.ndarray, scale: int) -> Image.Image:
    """``im`` with the boundary of ``mask`` (the frame's size) drawn in white."""
    if mask.ndim != 2 or not mask.any():
        return im
    inner = mask.copy()
    inner[1:-1, 1:-1] = (
        mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    )
    edge = np.kron(mask & ~inner, np.ones((scale, scale), dtype=bool))
    arr = np.array(im)
    if edge.shape == arr.shape[:2]:
        arr[edge] = 255
    return Image.fromarray(arr)
