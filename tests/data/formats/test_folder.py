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
