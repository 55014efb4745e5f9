"""Tiny trees in each real dataset's published layout, with real file types (JPEG/PNG, mp4, HDF5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image


def real_cfg(dataset: str, root: Path, **over):
    """A config reading ``dataset`` from ``root`` at 16 px; ``over`` holds dotted overrides.

    The fixture trees hold a handful of objects, so no validation split unless a test asks.
    """
    from convitac.config import build_config

    base = {
        "data.dataset": dataset,
        "data.root": str(root),
        "data.image_size": 16,
        "data.test_fraction": 0.3,
        "data.val_fraction": 0.0,
    }
    return build_config(None, {**base, **over})


def frame_colour(run: int, idx: int, touch: bool) -> int:
    """A grey level that encodes (run, frame index, modality), so pairing can be checked."""
    return (run * 60 + idx * 9 + (5 if touch else 0)) % 250


def write_video(path: Path, values: list[int], size: int = 32) -> None:
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        for v in values:
            for p in s.encode(
                av.VideoFrame.from_ndarray(np.full((size, size, 3), v, np.uint8), format="rgb24")
            ):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _img(path: Path, value: int, size: int = 24) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size, size, 3), value, np.uint8)).save(path, quality=95)


TAG_RUNS = ["20220101_000000", "20220102_000000", "20220103_000000"]


def make_touch_and_go(root: Path) -> Path:
    """Run 0: extracted JPEG frames 0..13; run 1: extracted PNG frames 0..13; run 2: videos only."""
    for r, name in enumerate(TAG_RUNS):
        d = root / "dataset" / name
        d.mkdir(parents=True)
        np.save(d / "time1.npy", np.arange(14.0))
        np.save(d / "time2.npy", np.arange(14.0))
        if r < 2:
            ext = "jpg" if r == 0 else "png"
            for i in range(14):
                _img(d / "video_frame" / f"{i:010d}.{ext}", frame_colour(r, i, False))
                _img(d / "gelsight_frame" / f"{i:010d}.{ext}", frame_colour(r, i, True))
        write_video(d / "video.mp4", [frame_colour(r, i, False) for i in range(14)])
        write_video(d / "gelsight.mp4", [frame_colour(r, i, True) for i in range(14)])
    (root / "label.txt").write_text("\n".join(TAG_RUNS) + "\n")
    (root / "category_reference.txt").write_text(
        "'0': 'Concrete',\n'1' : \"Plastik\"\n 7   Leather\n"
    )
    # run 0 frames 1..12 are Leather (7, soft), run 2 frames 2..12 are Wood (3); run 1 is test, Glass (2)
    train = [f"{TAG_RUNS[0]}/{i:010d}.jpg,7" for i in range(1, 13)] + [
        f"{TAG_RUNS[2]}/{i:010d}.jpg,3" for i in range(2, 13)
    ]
    train.append(f"{TAG_RUNS[0]}/0000000013.jpg,-1")  # Inconclusive: skipped
    test = [f"{TAG_RUNS[1]}/{i:010d}.jpg,2" for i in range(1, 12)]
    (root / "train.txt").write_text("\n".join(train) + "\n\n")
    (root / "test.txt").write_text("\n".join(test))  # last line without a newline
    (root / "train_rough.txt").write_text(
        "\n".join(f"{TAG_RUNS[0]}/{i:010d}.jpg,1" for i in range(1, 13)) + "\n"
    )
    (root / "test_rough.txt").write_text(
        "\n".join(f"{TAG_RUNS[1]}/{i:010d}.jpg,0" for i in range(1, 12)) + "\n"
    )
    return root


OF_MATERIALS = {
    "1": "Ceramic",
    "2": "Glass",
    "3": "Wood",
    "4": "Plastic",
    "5": "Iron",
    "6": "Steel",
}


def make_objectfolder_benchmark(root: Path) -> Path:
    """DATA_real/ with 6 objects x 3 instances, label.json of names, split.json."""
    split = {"train": [], "val": [], "test": []}
    for k, obj in enumerate(OF_MATERIALS):
        for inst in range(3):
            _img(root / "vision" / obj / f"{inst}.png", 10 * k + inst)
            _img(root / "touch" / obj / f"{inst}.png", 100 + 10 * k + inst)
            split["test" if k >= 5 else "val" if k == 4 else "train"].append([obj, f"{inst}.png"])
    (root / "label.json").write_text(json.dumps(OF_MATERIALS))
    (root / "split.json").write_text(json.dumps(split))
    return root


def make_objectfolder_raw(root: Path, csv_path: Path) -> tuple[Path, Path]:
    """Numbered object folders; each trial has GelSight PNGs and a camera video beside them."""
    for obj in ("1", "2", "3", "4"):
        for trial in ("0", "1"):
            contact = root / obj / "tactile_data" / trial / "0"
            for i in range(4):
                _img(contact / "gelsight" / f"{i}.png", 20 * i + int(obj))
            write_video(contact / "cam_view.mp4", [30 * i + int(obj) for i in range(5)])
    csv_path.write_text(
        "object,material,hardness,roughness\n1,Ceramic,1,0\n2,wood,1,1\n3,Plastic,,\n4,Steel,1,0\n"
    )
    return root, csv_path


FOS_OBJECTS = [
    "cinnamon",
    "potato",
    "lime",
    "unlisted_mug",
    "metal_can",
    "soft_zebra",
]  # MViTac names + one other


def make_feeling_of_success(root: Path, files: int = 3, grasps: int = 4) -> Path:
    """calandra_corl2017_XXX.h5 files, each a root group data/i0..iN of grasps."""
    import h5py

    root.mkdir(parents=True, exist_ok=True)
    for f in range(files):
        with h5py.File(root / f"calandra_corl2017_{f:03d}.h5", "w") as fh:
            data = fh.create_group("data")
            for g in range(grasps):
                grp = data.create_group(f"i{g}")
                obj = FOS_OBJECTS[(f * grasps + g) % len(FOS_OBJECTS)]
                for stage in ("before", "during", "after"):
                    grp.create_dataset(
                        f"kinectA_rgb_{stage}", data=np.full((24, 32, 3), 10 * g + f, np.uint8)
                    )
                    grp.create_dataset(
                        f"gelsightA_{stage}", data=np.full((30, 40, 3), 100 + g, np.uint8)
                    )
                    grp.create_dataset(
                        f"gelsightB_{stage}", data=np.full((30, 40, 3), 200 + g, np.uint8)
                    )
                grp.attrs["is_gripping"] = (f + g) % 2
                grp.attrs["object_name"] = obj.encode()
    return root
