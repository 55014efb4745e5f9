import csv
import json

import numpy as np
import pytest
from PIL import Image

from convitac.data import create_dataset
from convitac.data.formats.folder import MANIFEST, FolderDataset, write_folder
from convitac.data.splits import split_by_group
from convitac.errors import DataError


@pytest.fixture()
def folder(tmp_path, tiny_data):
    ds = tiny_data.subset(np.arange(24))
    splits = split_by_group(ds.object_ids, 0.3, 0.0, seed=0)
    write_folder(ds, tmp_path / "f", splits)
    return tmp_path / "f", ds, splits


def test_round_trip_gives_same_tensors_and_labels(folder):
    root, ds, splits = folder
    back = FolderDataset(root)
    assert len(back) == len(ds)
    by_seq = {s: i for i, s in enumerate(ds.meta["sequence_id"])}
    for j in range(len(back)):
        s = back[j]
        i = by_seq[s["meta"]["sequence_id"]]
        assert np.array_equal(s["vision"].numpy(), ds.vision[i])
        assert np.array_equal(s["touch"].numpy(), ds.touch[i])
        assert s["labels"] == {t: int(ds.labels[t][i]) for t in ds.labels}
        assert s["meta"]["object_id"] == ds.meta["object_id"][i]
    assert {k: len(v) for k, v in back.splits().items()} == {
        k: len(v) for k, v in splits.items() if len(v)
    }


def test_folder_dataset_through_the_registry(folder):
    root, ds, _ = folder
    splits = create_dataset(dataset="folder", root=str(root), image_size=32)
    assert sum(len(s) for s in splits.values()) == len(ds)
    train_objs, test_objs = set(splits["train"].object_ids), set(splits["test"].object_ids)
    assert not train_objs & test_objs


def _rewrite(root, fn):
    path = root / MANIFEST
    rows = list(csv.DictReader(path.open()))
    fields = list(rows[0].keys())
    rows, fields = fn(rows, fields)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def test_missing_column_is_named(folder):
    root = folder[0]
    _rewrite(
        root,
        lambda rows, f: (
            [{k: v for k, v in r.items() if k != "touch"} for r in rows],
            [x for x in f if x != "touch"],
        ),
    )
    with pytest.raises(DataError, match=r"missing column\(s\) \['touch'\]"):
        FolderDataset(root)


def test_bad_label_names_row_and_column(folder):
    root = folder[0]

    def bad(rows, f):
        rows[2]["material"] = "wood"
        return rows, f

    _rewrite(root, bad)
    with pytest.raises(DataError, match=r"manifest.csv row 4: column 'material'.*'wood'"):
        FolderDataset(root)


def test_missing_file_names_row_and_path_and_skip_mode_counts(folder):
    root = folder[0]
    rows = list(csv.DictReader((root / MANIFEST).open()))
    victim = root / rows[5]["touch"].split(";")[0]
    victim.unlink()
    with pytest.raises(DataError, match=rf"row 7: missing image file .*{victim.name}"):
        FolderDataset(root)
    ds = FolderDataset(root, skip_missing=True)
    assert len(ds) == len(rows) - 1 and len(ds.skipped) == 1 and victim.name in ds.skipped[0]


def test_unreadable_image_names_row_and_path(folder):
    root = folder[0]
    rows = list(csv.DictReader((root / MANIFEST).open()))
    victim = root / rows[0]["vision"].split(";")[1]
    victim.write_bytes(b"not a png")
    ds = FolderDataset(root)
    with pytest.raises(DataError, match=rf"row 2: unreadable image .*{victim.name}"):
        ds[0]


def test_no_manifest_is_named(tmp_path):
    with pytest.raises(DataError, match="no manifest: expected .*manifest.csv"):
        FolderDataset(tmp_path)


def test_images_are_resized_to_image_size(tmp_path):
    (tmp_path / "v.png").parent.mkdir(exist_ok=True)
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(tmp_path / "v.png")
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(tmp_path / "t.png")
    (tmp_path / MANIFEST).write_text("split,group,vision,touch,material\ntrain,a,v.png,t.png,1\n")
    (tmp_path / "classes.json").write_text('{"material": 3}')
    s = FolderDataset(tmp_path, image_size=16)[0]
    assert s["vision"].shape == (1, 3, 16, 16) and s["touch"].shape == (1, 3, 16, 16)
    assert s["labels"]["material"] == 1 and s["labels"]["grasp"] == -1


def _set(root, row, **cells):
    def fn(rows, f):
        rows[row].update(cells)
        return rows, f + [c for c in cells if c not in f]

    _rewrite(root, fn)


def test_classes_are_declared_and_a_label_outside_them_names_row_column_value(folder):
    root, ds, _ = folder
    declared = json.loads((root / "classes.json").read_text())
    assert FolderDataset(root).classes["material"] == declared["material"]
    n = len(declared["material"])
    _set(root, 3, material=str(n + 90))
    with pytest.raises(
        DataError, match=rf"row 5: column 'material': label {n + 90} is outside the {n} "
    ):
        FolderDataset(root)
    _set(root, 3, material="0", hardness="7")  # a binary task stays binary
    with pytest.raises(DataError, match=r"row 5: column 'hardness': label 7 is outside the 2 "):
        FolderDataset(root)


def test_undeclared_material_classes_are_an_error_that_says_how_to_declare(folder):
    root = folder[0]
    (root / "classes.json").unlink()
    with pytest.raises(DataError, match=r"column 'material' has labels .*classes.json"):
        FolderDataset(root)


def test_a_name_column_declares_the_classes(folder):
    root = folder[0]
    (root / "classes.json").unlink()

    def named(rows, f):  # labels 0..k-1, each named
        ids = sorted({int(r["material"]) for r in rows})
        for r in rows:
            r["material"] = str(ids.index(int(r["material"])))
            r["material_name"] = f"m{r['material']}"
        return rows, f + ["material_name"]

    _rewrite(root, named)
    k = len({r["material"] for r in csv.DictReader((root / MANIFEST).open())})
    assert FolderDataset(root).classes["material"] == [f"m{i}" for i in range(k)]
    _set(root, 0, material_name="other")
    with pytest.raises(
        DataError, match=r"column 'material_name': label \d+ is named 'm\d+' here and 'other'"
    ):
        FolderDataset(root)


def test_unknown_split_group_in_two_splits_and_duplicates_are_errors(folder, capsys):
    root, _, _ = folder
    original = (root / MANIFEST).read_text()
    _set(root, 1, split="tset")
    with pytest.raises(DataError, match=r"row 3: column 'split': unknown split 'tset'"):
        FolderDataset(root)
    (root / MANIFEST).write_text(original)
    rows = list(csv.DictReader((root / MANIFEST).open()))
    j = next(i for i, r in enumerate(rows) if r["split"] != rows[0]["split"])
    _set(root, j, group=rows[0]["group"])
    with pytest.raises(DataError, match=rf"row {j + 2}: group .* is in split .* row 2 put it in"):
        FolderDataset(root)
    (root / MANIFEST).write_text(original)
    labels = {t: rows[4][t] for t in ("material", "hardness", "roughness", "grasp")}
    _set(
        root,
        5,
        vision=rows[4]["vision"],
        touch=rows[4]["touch"],
        group=rows[4]["group"],
        split=rows[4]["split"],
        **labels,
    )
    with pytest.raises(DataError, match=r"row 7: lists the same frames as .*row 6"):
        FolderDataset(root)
    ds = FolderDataset(root, allow_duplicates=True)
    assert len(ds) == len(rows) - 1 and ds.duplicates == 1
    assert "dropped 1 duplicate row" in capsys.readouterr().out
    # a duplicate that disagrees on a label is never dropped silently, whatever the flag
    _set(root, 5, material=str((int(rows[4]["material"]) + 1) % 8))
    for flag in (False, True):
        with pytest.raises(
            DataError, match=r"row 7: lists the same frames as .*row 6 with other labels \(material"
        ):
            FolderDataset(root, allow_duplicates=flag)


# ---- issue 23: every manifest is read one way; nothing is followed, dropped or kept silently ----
def test_a_manifest_with_a_byte_order_mark_reads_like_any_other(folder):
    root, ds, _ = folder
    text = (root / MANIFEST).read_text()
    (root / MANIFEST).write_bytes(b"\xef\xbb\xbf" + text.encode())  # as spreadsheets save UTF-8
    assert len(FolderDataset(root)) == len(ds)


def test_an_empty_manifest_says_it_is_empty(folder):
    root = folder[0]
    (root / MANIFEST).write_text("")
    with pytest.raises(DataError, match=r"manifest.csv is empty \(0 bytes\)"):
        FolderDataset(root)


def test_frame_paths_outside_the_dataset_folder_are_refused_unless_allowed(folder, tmp_path):
    root = folder[0]
    rows = list(csv.DictReader((root / MANIFEST).open()))
    outside = tmp_path / "elsewhere.png"
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(outside)
    for cell in ("../elsewhere.png", str(outside)):
        _set(root, 0, vision=";".join([cell] * len(rows[0]["vision"].split(";"))))
        with pytest.raises(DataError, match=r"row 2: frame .* is outside the dataset folder"):
            FolderDataset(root)
        assert len(FolderDataset(root, allow_outside_root=True)) == len(rows)


def test_duplicates_are_reported_only_when_dropping_them_was_asked(folder, capsys):
    root = folder[0]
    rows = list(csv.DictReader((root / MANIFEST).open()))
    same = {k: rows[0][k] for k in rows[0] if k != "sequence_id"}
    _set(root, 1, **same)
    from convitac.config import build_config
    from convitac.data.tasks import declared_names

    cfg = build_config(None, {"data.dataset": "folder", "data.root": str(root)})
    assert declared_names(cfg)["material"]  # what `train` reads first: the class names
    with pytest.raises(DataError, match="a duplicate row"):
        create_dataset(cfg)
    assert "dropped" not in capsys.readouterr().out  # no note about a flag that was not given


def test_skip_missing_skips_and_counts_unreadable_images(folder, capsys):
    root = folder[0]
    rows = list(csv.DictReader((root / MANIFEST).open()))
    bad = root / rows[3]["vision"].split(";")[0]
    bad.write_bytes(bad.read_bytes()[:40])  # a truncated PNG
    with pytest.raises(DataError, match=r"unreadable image .*" + bad.name):
        create_dataset(dataset="folder", root=str(root), image_size=32)
    splits = create_dataset(dataset="folder", root=str(root), image_size=32, skip_missing=True)
    assert sum(len(s) for s in splits.values()) == len(rows) - 1
    assert "skipped 1 sample(s) with missing or unreadable files" in capsys.readouterr().out


def test_unlabelled_rows_are_counted_per_split(folder, capsys):
    from convitac.data.tasks import select_task

    root = folder[0]
    _set(root, 0, grasp="")
    _set(root, 1, grasp="")
    splits = create_dataset(dataset="folder", root=str(root), image_size=32)
    select_task(splits, "grasp", "folder", 2)
    out = capsys.readouterr().out
    assert "samples have no grasp label and are left out" in out
    n = sum(int(x.split(" of ")[0].split()[-1]) for x in out.splitlines() if "left out" in x)
    assert n == 2


def test_sixteen_bit_images_are_scaled_not_clipped(tmp_path):
    from convitac.data.decode import read_image

    ramp = (np.arange(64 * 64, dtype=np.uint32).reshape(64, 64) * 16).astype(np.uint16)
    path = tmp_path / "deep.png"
    Image.fromarray(ramp).save(path)  # PIL writes a 16-bit grayscale PNG
    assert Image.open(path).mode.startswith("I")
    frame = read_image(path)
    assert frame.dtype == np.uint8 and frame.shape == (3, 64, 64)
    expected = np.round(ramp / 257.0)
    assert np.abs(frame[0].astype(float) - expected).max() <= 1
    assert (frame == 255).mean() < 0.01  # PIL's own conversion turns 99.6% of it white


def test_verify_calls_a_header_only_manifest_a_problem(folder, capsys):
    from convitac.data.verify import verify_folder

    root = folder[0]
    header = (root / MANIFEST).read_text().splitlines()[0]
    (root / MANIFEST).write_text(header + "\n")
    problems = verify_folder(root)
    assert problems and "no samples" in problems[0]
    assert "1 problem(s)" in capsys.readouterr().out


def test_clear_folder_removes_what_convitac_wrote_and_nothing_else(folder):
    from convitac.data.formats.folder import clear_folder

    root = folder[0]
    (root / "notes.txt").write_text("mine")
    (root / "vision" / "mine.png").write_bytes(b"x")
    frames = list((root / "vision").glob("0*.png")) + list((root / "touch").glob("*.png"))
    removed = clear_folder(root)
    assert set(frames) <= set(removed) and not (root / MANIFEST).exists()
    assert (root / "notes.txt").read_text() == "mine" and (root / "vision" / "mine.png").exists()
    assert not (root / "touch").exists()  # emptied, so removed
