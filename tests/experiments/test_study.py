"""The study runner: cells, files, resumability and statistics checked by hand."""

import csv
import json
import math

import pytest

from convitac.config import build_config
from convitac.experiments.demo import QUICK
from convitac.experiments.stats import paired, t_quantile_975
from convitac.experiments.study import parse_variant, run_study

TINY = {**QUICK, "synthetic.num_samples": 192, "run.progress": "false"}


def _hand_check(out, variants, reference):
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    by = {(int(r["seed"]), r["variant"]): float(r["test_accuracy"]) for r in rows}
    seeds = sorted({s for s, _ in by})
    md = (out / "results.md").read_text()
    for v in variants:
        if v == reference:
            continue
        d = [by[s, v] - by[s, reference] for s in seeds]
        m = sum(d) / len(d)
        sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
        half = t_quantile_975(len(d) - 1) * sd / math.sqrt(len(d))
        wtl = f"{sum(x > 0 for x in d)}/{sum(x == 0 for x in d)}/{sum(x < 0 for x in d)}"
        line = next(
            line for line in md.splitlines() if line.startswith(f"| {v} | {len(d)} | {m:+.3f}")
        )
        assert f"[{m - half:+.3f}, {m + half:+.3f}]" in line and f"| {wtl} |" in line
    return rows


def test_tiny_study_writes_files_and_statistics_match_a_hand_computation(tmp_path):
    cfg = build_config(None, TINY)
    variants = ["no_cec", "cec", "learned"]
    res = run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    for f in ("results.csv", "results.md", "study.png"):
        assert (tmp_path / f).is_file() and (tmp_path / f).stat().st_size > 0, f
    rows = _hand_check(tmp_path, variants, "no_cec")
    assert len(rows) == 6
    assert all(float(r["val_accuracy"]) >= 0 for r in rows)
    # modality use travels with every cell: test accuracy with each stream swapped or averaged
    for key in ("touch_swapped", "vision_swapped", "touch_mean", "vision_mean"):
        assert all(0 <= float(r[f"{key}_accuracy"]) <= 1 for r in rows)
        # and val's, on which a remedy is chosen: measured on val's own samples, not test's
        assert all(0 <= float(r[f"val_{key}_accuracy"]) <= 1 for r in rows)
    md = (tmp_path / "results.md").read_text()
    assert "Modality use (test" in md and "Modality use (val" in md
    cell = json.loads(next((tmp_path / "cells").glob(f"{rows[0]['cell']}.json")).read_text())
    assert cell["val_touch_swapped_accuracy"] == pytest.approx(
        float(rows[0]["val_touch_swapped_accuracy"])
    )
    # one Stage 1 per seed, shared by the variants that need it
    assert len(list((tmp_path / "runs" / "seed0").glob("s1-*"))) == 1
    # its val score travels to the cells that condition on it, with the "not trained" mark
    cec = [r for r in rows if r["variant"] == "cec"]
    assert all(float(r["stage1_val_nt_xent_chance"]) > 0 for r in cec)
    assert all(r["stage1_val_nt_xent"] == "" for r in rows if r["variant"] == "no_cec")
    marked = [r for r in cec if r["stage1_not_trained"] == "True"]
    warning = f"**{len(marked)} of 6 cells condition on a Stage-1 encoder that did not train**"
    assert (warning in md) == bool(marked)
    # resumable: a rerun finds every cell done and trains nothing
    before = (tmp_path / "results.csv").read_text()
    again = run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    assert (tmp_path / "results.csv").read_text() == before
    assert again["summary"]["cec"]["k"] == 2 == res["summary"]["cec"]["k"]


def test_variant_parsing_and_rejections(tmp_path):
    assert parse_variant("cec_residual")[1]["model.cec_residual"] is True
    name, over = parse_variant("wide:model.embed_dim=64,train.lr=0.01")
    assert name == "wide" and over == {"model.embed_dim": "64", "train.lr": "0.01"}
    with pytest.raises(ValueError, match="unknown variant"):
        parse_variant("cecc")
    with pytest.raises(ValueError, match="changes the data"):
        run_study(build_config(None, TINY), ["no_cec", "x:synthetic.noise=0.1"], [0], tmp_path)


def test_paired_statistics_by_hand():
    p = paired([0.8, 0.9, 0.7, 0.75], [0.7, 0.85, 0.72, 0.75])
    d = [0.1, 0.05, -0.02, 0.0]
    m = sum(d) / 4
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / 3)
    assert p.mean == pytest.approx(m) and p.std == pytest.approx(sd)
    assert p.high - p.mean == pytest.approx(3.1824 * sd / 2, rel=1e-4)  # the printed 4 digits
    assert (p.wins, p.ties, p.losses, p.k) == (2, 1, 1, 4) and p.wtl == "2/1/1"
    from scipy import stats

    assert p.p == pytest.approx(
        stats.ttest_rel([0.8, 0.9, 0.7, 0.75], [0.7, 0.85, 0.72, 0.75]).pvalue
    )


def test_t_quantiles_are_exact_at_any_degrees_of_freedom():
    # two-sided 95% quantiles from printed tables (4 digits)
    for df, q in (
        (1, 12.7062),
        (4, 2.7764),
        (30, 2.0423),
        (40, 2.0211),
        (60, 2.0003),
        (120, 1.9799),
    ):
        assert t_quantile_975(df) == pytest.approx(q, abs=1e-4)
    assert t_quantile_975(10_000) == pytest.approx(1.9602, abs=1e-4)


def test_holm_adjustment_by_hand():
    from convitac.experiments.stats import holm

    # sorted 0.01, 0.02, 0.04 -> 3 x 0.01, 2 x 0.02, max(1 x 0.04, previous)
    assert holm([0.04, 0.01, 0.02]) == pytest.approx([0.04, 0.03, 0.04])
    assert holm([0.5, float("nan"), 0.01])[2] == pytest.approx(0.02)
    assert holm([0.9, 0.8]) == [1.0, 1.0]  # 2 x 0.8 capped at 1; monotone after it
    assert holm([0.03, 0.2]) == pytest.approx([0.06, 0.2])


@pytest.mark.slow
def test_demo_study_machinery_two_seeds_one_epoch(tmp_path):
    """The demo preset's study at one epoch: all files, and statistics equal a hand computation."""
    cfg = build_config(
        "demo", {"train.epochs": 1, "contrastive.epochs": 1, "run.progress": "false"}
    )
    variants = ["no_cec", "learned", "random_frozen", "cec"]
    run_study(cfg, variants, [0, 1], tmp_path, progress=False)
    assert (tmp_path / "study.png").is_file()
    assert len(_hand_check(tmp_path, variants, "no_cec")) == 8


def test_a_changed_configuration_recomputes_instead_of_mixing(tmp_path):
    cfg = build_config(None, TINY)
    run_study(cfg, ["no_cec"], [0], tmp_path, progress=False)
    first = (tmp_path / "results.csv").read_text()
    other = build_config(None, {**TINY, "train.lr": 0.003})
    res = run_study(other, ["no_cec"], [0], tmp_path, progress=False)
    assert len(res["rows"]) == 1 and (tmp_path / "results.csv").read_text() != first
    cells = list((tmp_path / "cells").glob("*.json"))
    assert len(cells) == 2  # one per configuration, never overwritten by the other
    # and back: the first configuration's cell is found again, nothing retrained
    again = run_study(cfg, ["no_cec"], [0], tmp_path, progress=False)
    assert (tmp_path / "results.csv").read_text() == first and len(again["rows"]) == 1


def test_stage1_keys_differ_across_data_settings():
    from convitac.experiments.launch import stage1_key

    base = build_config(None, TINY)
    keys = {stage1_key(base)}
    for key, value in (
        ("synthetic.num_samples", 300),
        ("synthetic.num_objects", 48),
        ("synthetic.version", 2),
        ("data.image_size", 48),
        ("data.dataset", "touch_and_go"),
        ("data.root", "/elsewhere"),
        ("data.protocol", "objects"),
        ("model.token_grid", 2),
        ("contrastive.temperature", 0.3),
    ):
        c = build_config(None, {**TINY, key: value})
        keys.add(stage1_key(c))
    assert len(keys) == 10
    # what Stage 1 does not depend on keeps the key: the task, Stage 2, the labelled share
    for key, value in (("data.task", "grasp"), ("train.lr", 0.5), ("train.label_fraction", 0.1)):
        assert stage1_key(build_config(None, {**TINY, key: value})) == stage1_key(base)


def test_where_data_is_cached_is_not_part_of_a_cell():
    """A sim-world study rerun with another --synthetic.cache recomputed every cell: the cache's
    place and the number of loader / renderer processes do not change what a cell computes."""
    from convitac.experiments.launch import config_key, stage1_key

    base = build_config(None, TINY)
    for key, value in (
        ("synthetic.cache", "/elsewhere/sim"),
        ("synthetic.workers", 2),
        ("data.cache", "/elsewhere/cache"),
        ("data.num_workers", 2),
    ):
        c = build_config(None, {**TINY, key: value})
        assert config_key(c) == config_key(base), key
        assert stage1_key(c) == stage1_key(base), key
    assert config_key(build_config(None, {**TINY, "synthetic.noise": 0.1})) != config_key(base)


def test_a_changed_option_invalidates_its_stored_cells_and_only_those(monkeypatch):
    """OGM-GE's formula was corrected after docs/results/modality-sim was stored, and its cec_ogm
    cells kept their keys: that committed store, copied back to rerun them, returned the old
    form's results. Since train.ogm_alpha has a key revision, every committed cell of the other six
    variants keeps its key (they are found, not retrained) and each cec_ogm cell gets a new one;
    raising a revision moves exactly the keys that set the option."""
    from pathlib import Path

    from convitac.config import override, validate
    from convitac.experiments import launch
    from convitac.experiments.study import seed_config

    root = Path(__file__).resolve().parents[2] / "docs" / "results" / "modality-sim"
    variants = json.loads((root / "study.json").read_text())["variants"]  # name -> overrides
    with (root / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 35 and {r["variant"] for r in rows} == set(variants)
    cfg = build_config("sim", {"synthetic.workers": 1, "run.progress": False})

    def key(row):
        c = seed_config(cfg, int(row["seed"]))
        for name, value in variants[row["variant"]].items():
            override(c, name, value)
        return launch.config_key(validate(c))

    keys = {(r["seed"], r["variant"]): key(r) for r in rows}
    for r in rows:
        if r["variant"] == "cec_ogm":
            assert keys[r["seed"], r["variant"]] != r["cell"]
        else:
            assert keys[r["seed"], r["variant"]] == r["cell"], (r["seed"], r["variant"])
    monkeypatch.setitem(launch.KEY_REVISIONS, "train.ogm_alpha", 1)
    assert all(key(r) == r["cell"] for r in rows)  # revision 1: the form they were made with
    monkeypatch.setitem(launch.KEY_REVISIONS, "train.ogm_alpha", 3)
    moved = {(r["seed"], r["variant"]) for r in rows if key(r) != keys[r["seed"], r["variant"]]}
    assert moved == {(r["seed"], r["variant"]) for r in rows if r["variant"] == "cec_ogm"}


def test_a_setting_added_at_its_default_keeps_the_stage1_key(monkeypatch):
    """Stage-1 encoders stay reusable when a later version adds a data option at its default
    (as data.background and data.normalize were added): only values off the default count."""
    import dataclasses

    from convitac import config as config_mod
    from convitac.experiments import launch

    cfg = build_config(None, TINY)
    before = launch.stage1_key(cfg)
    extended = dataclasses.make_dataclass(
        "DataConfig",
        [("future_option", str, dataclasses.field(default="off"))],
        bases=(config_mod.DataConfig,),
    )

    def later_defaults() -> config_mod.Config:
        c = config_mod.Config()
        c.data = extended(**vars(c.data))
        return c

    monkeypatch.setattr(launch, "Config", later_defaults)
    cfg.data = extended(**vars(cfg.data))
    assert launch.stage1_key(cfg) == before
    cfg.data.future_option = "on"
    assert launch.stage1_key(cfg) != before


def test_label_fractions_share_stage1_and_subset_objects_by_class(tmp_path):
    from convitac.data import create_dataset
    from convitac.data.tasks import labelled_subset

    cfg = build_config(None, {**TINY, "synthetic.num_objects": 48, "synthetic.num_samples": 256})
    train = create_dataset(cfg)["train"]
    part = labelled_subset(train, "material", 0.25, 0)
    objs = set(part.object_ids)
    per_class = {}
    for o, y in zip(part.object_ids, part.labels["material"], strict=True):
        per_class.setdefault(int(y), set()).add(o)
    assert set(per_class) == set(int(y) for y in train.labels["material"])  # every class kept
    assert len(objs) < len(set(train.object_ids)) / 2
    assert set(labelled_subset(train, "material", 0.25, 0).object_ids) == objs  # same subset
    res = run_study(
        cfg, ["no_cec", "cec"], [0], tmp_path, progress=False, label_fractions=[0.25, 1.0]
    )
    assert {r["label_fraction"] for r in res["rows"]} == {0.25, 1.0}
    assert len(list((tmp_path / "runs" / "seed0").glob("s1-*"))) == 1  # one Stage 1 for both
    assert (tmp_path / "label_efficiency.png").is_file()
    assert "labels of 25% of the training objects" in (tmp_path / "results.md").read_text()


def test_data_sizes_scale_objects_alike_and_give_each_size_its_own_stage1(tmp_path):
    from convitac.data import create_dataset
    from convitac.errors import UserError
    from convitac.experiments.study import data_points

    cfg = build_config(None, {**TINY, "synthetic.num_objects": 48, "synthetic.num_samples": 192})
    points = data_points(cfg, [1.0, 0.5], [96, 192])
    assert [(p.samples, p.objects, p.fraction) for p in points] == [
        (192, 48, 1.0),
        (192, 48, 0.5),
        (96, 24, 1.0),
        (96, 24, 0.5),
    ]  # fmt: skip: 4 samples per object at every size, largest first
    assert [p.suffix for p in points] == ["@n192", "@n192@0.5", "@n96", "@n96@0.5"]
    plain = run_study(cfg, ["no_cec", "cec"], [0], tmp_path, progress=False)
    res = run_study(cfg, ["no_cec", "cec"], [0], tmp_path, progress=False, data_sizes=[96, 192])
    rows = {(int(r["num_samples"]), r["variant"]): r for r in res["rows"]}
    assert {(n, int(r["num_objects"])) for (n, _), r in rows.items()} == {(96, 24), (192, 48)}
    small = build_config(None, {**TINY, "synthetic.num_objects": 24, "synthetic.num_samples": 96})
    for n, c in ((96, small), (192, cfg)):
        assert rows[n, "cec"]["train_samples"] == len(create_dataset(c)["train"])
    assert rows[96, "cec"]["train_samples"] < rows[192, "cec"]["train_samples"]
    # the config's own size is the plain study's cell (the same key: taken from the store)
    assert {r["cell"] for r in plain["rows"]} == {rows[192, v]["cell"] for v in ("no_cec", "cec")}
    assert res["summary"]["cec"]["test_accuracy"][0] == rows[192, "cec"]["test_accuracy"]
    runs = tmp_path / "runs" / "seed0"
    assert len(list(runs.glob("s1-*"))) == 2  # one Stage 1 per size
    assert len(list(runs.glob("no_cec@n96-*"))) == 1 and not list(runs.glob("no_cec@n192-*"))
    assert (tmp_path / "data_scaling.png").is_file()
    md = (tmp_path / "results.md").read_text()
    assert "(a world of 96 samples, 24 objects)" in md
    n192, n96 = (rows[n, "cec"]["train_samples"] for n in (192, 96))
    assert f"| variant | n=192 ({n192} train) | n=96 ({n96} train) |" in md  # the axes table
    cec = [rows[n, "cec"]["test_accuracy"] for n in (192, 96)]
    assert f"| cec | {cec[0]:.3f} ± 0.000 | {cec[1]:.3f} ± 0.000 |" in md.replace(" † 1", "")
    assert json.loads((tmp_path / "study.json").read_text())["data_sizes"] == [192, 96]
    # without --label-fractions the config's own share is the one point (it was overwritten by 1)
    assert data_points(build_config(None, {"train.label_fraction": 0.25}), None, None) == [
        data_points(cfg, [0.25], None)[0]
    ]
    with pytest.raises(UserError, match="--data-sizes must be positive"):
        data_points(cfg, [1.0], [0])
    real = build_config(None, {**TINY, "data.dataset": "folder"})
    with pytest.raises(UserError, match="scales the synthetic world; data.dataset is 'folder'"):
        data_points(real, [1.0], [800])


def test_data_scaling_plot_draws_each_seed_and_keeps_the_interval_inside_0_1(tmp_path, monkeypatch):
    """A bimodal row (one seed collapsed, two trained) has a t interval past both bounds at 3
    seeds: the band stops at 0 and 1, each seed's cell is drawn, and chance is a line."""
    from matplotlib.figure import Figure

    from convitac.experiments.study import plot_data_scaling

    seen = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, path, **k: seen.append(fig))
    rows = [
        {"variant": v, "seed": s, "num_samples": n, "train_samples": n * 0.6,
         "test_accuracy": acc, "test_chance": 0.125, "best_epoch": 20, "epochs_run": 40}
        for n in (800, 1600)
        for v, accs in (("cec", (0.1, 0.95, 0.95)), ("no_cec", (0.8, 0.82, 0.84)))
        for s, acc in enumerate(accs)
    ]  # fmt: skip
    plot_data_scaling(rows, ["no_cec", "cec"], tmp_path / "d.png")
    (ax,) = seen[0].axes
    assert ax.get_ylim() == (0.0, 1.02)
    bands = [c.get_paths()[0].vertices[:, 1] for c in ax.collections]
    assert len(bands) == 2 and all(b.min() >= 0.0 and b.max() <= 1.0 for b in bands)
    assert bands[1].max() == 1.0 and bands[1].min() == 0.0  # cec's interval is clipped
    dots = sorted(sorted(line.get_ydata()) for line in ax.lines if line.get_linestyle() == "None")
    assert [0.1, 0.95, 0.95] in dots and [0.8, 0.82, 0.84] in dots and len(dots) == 4
    assert any(list(line.get_ydata()) == [0.125, 0.125] for line in ax.lines)  # chance


def test_tuned_folder_gives_each_variant_its_familys_space(tmp_path, monkeypatch, capsys):
    from convitac.experiments import study
    from convitac.experiments.tuned import family_of

    assert [family_of(n) for n in ("convitac_micro", "test_convitac", "vtfsa_micro", "test_stam")] == [
        "convitac", "convitac", "vtfsa", "stam",
    ]  # fmt: skip
    tuned = tmp_path / "tune"
    for name, family, over, lr in (
        ("convitac", "convitac", {"model.conditioning": "both"}, 0.002),
        ("convitac_no_cec", "convitac", {"model.conditioning": "none"}, 0.0005),
        ("vtfsa", "vtfsa", {}, 0.003),
    ):
        (tuned / name).mkdir(parents=True)
        (tuned / name / "best.json").write_text(json.dumps({
            "space": name, "family": family, "space_overrides": over, "finished_trials": 16,
            "overrides": {"train.lr": lr, "train.weight_decay": 0.01}, "value": 0.5, "trial": 3,
            **({"task": "grasp"} if name == "vtfsa" else {}),  # searched on another task's val
        }))  # fmt: skip
    seen = {}

    class Store:  # every cell's result, without training
        def get(self, key):
            return {"val_accuracy": 0.5, "val_macro_f1": 0.5, "test_accuracy": 0.5,
                    "test_macro_f1": 0.5, "wall_s": 1.0, "best_epoch": 2, "epochs_run": 3,
                    "params_mib": 1.0}  # fmt: skip

        def damaged(self):
            return {}

    def capture(jobs, *a):  # the resolved configs of the cells
        seen.update(
            {j.name.split("/")[1].split("-")[0]: j.config for j in jobs if j.kind != "stage1"}
        )
        return Store()

    monkeypatch.setattr(study, "execute", capture)
    monkeypatch.setattr(study, "plot_study", lambda *a: None)
    monkeypatch.setattr(study, "plot_data_scaling", lambda *a: None)
    variants = ["no_cec", "cec", "learned", "vtfsa:model.name=test_vtfsa",
                "fast:model.conditioning=both,train.lr=0.01", "calandra:model.name=test_calandra"]  # fmt: skip
    run_study(build_config(None, TINY), variants, [0], tmp_path / "s", progress=False,
              data_sizes=[96, 192], tuned=[tuned])  # fmt: skip  # as the CLI gives it
    err = capsys.readouterr().err  # said before anything runs, not only in the report after
    assert f"note: {tuned} has no tuned space of the family of the variants calandra:" in err
    md = (tmp_path / "s" / "results.md").read_text()
    assert "Variants and the space they took: no_cec: `convitac_no_cec`; cec: `convitac`" in md
    assert "Untuned variants (no tuned space of their family): calandra" in md
    task = build_config(None, TINY).data.task
    assert "- `vtfsa` (vtfsa): 16 finished trials on `grasp`, best val 0.500" in md
    assert (
        f"In the `{task}` task, vtfsa takes the configuration searched on `grasp`'s val: no "
        f"search on `{task}` that fits it was given." in md
    )
    meta = json.loads((tmp_path / "s" / "study.json").read_text())["tuned"]
    assert isinstance(meta["from"], str)  # one folder is written as before: axis reads compare
    took = meta["variants"]
    assert took["vtfsa"] == "vtfsa" and took["calandra"] is None and took["fast"] == "convitac"
    lr = {name: c["train"]["lr"] for name, c in seen.items()}
    assert lr["no_cec@n192"] == lr["no_cec@n96"] == 0.0005  # the space without conditioning
    assert lr["cec@n192"] == lr["learned@n192"] == 0.002  # CEC's space and its control
    assert lr["vtfsa@n96"] == 0.003
    assert lr["fast@n192"] == 0.01  # the variant's own override defines it: applied last
    assert seen["fast@n192"]["train"]["weight_decay"] == 0.01  # the rest of the space kept
    assert lr["calandra@n192"] == build_config(None, TINY).train.lr  # no space: untuned
    assert seen["vtfsa@n96"]["synthetic"]["num_samples"] == 96  # the data point kept


def test_one_seed_prints_no_interval_rather_than_nan():
    from convitac.experiments.study import format_summary, summarize

    row = {"val_macro_f1": 0.5, "test_macro_f1": 0.5, "wall_s": 1.0, "epochs_run": 3}
    rows = [
        {**row, "seed": 0, "variant": "a", "val_accuracy": 0.5, "test_accuracy": 0.4,
         "params_mib": 1.0},
        {**row, "seed": 0, "variant": "b", "val_accuracy": 0.6, "test_accuracy": 0.5,
         "params_mib": 1.0},
    ]  # fmt: skip
    text = format_summary(summarize(rows, ["a", "b"], "a"), rows, "a")
    assert "nan" not in text
    assert "| b | 1 | +0.100 | - | 1/0/0 | - | +0.100 | - | 1/0/0 |" in text
    # no default hypothesis among a, b: the family is b - a; one seed has no t, no threshold
    assert "| b - a | 1 | +0.100 | - | 1/0/0 | - | - | - | - | - | +0.100 | 1/0/0 |" in text


def test_study_cells_decision_rule_checked_by_hand(load_benchmark):
    mod = load_benchmark("study_cells")

    def row(variant, seed, val, swapped):
        return {"variant": variant, "seed": seed, "val_accuracy": val,
                "val_touch_swapped_accuracy": swapped}  # fmt: skip

    rows = [
        row("no_cec", 0, 0.70, 0.50), row("no_cec", 1, 0.60, 0.40),  # swap loss 0.20
        row("cec", 0, 0.50, 0.48), row("cec", 1, 0.52, 0.50),  # 0.02, val 0.51
        row("aux", 0, 0.66, 0.44), row("aux", 1, 0.62, 0.42),  # 0.21 keeps, val 0.64
        row("pool", 0, 0.80, 0.70), row("pool", 1, 0.78, 0.68),  # 0.10 below, val 0.79
        row("wide", 0, 0.60, 0.30), row("wide", 1, 0.58, 0.30),  # 0.29 keeps, val 0.59
    ]  # fmt: skip
    best, lines = mod.decide(rows, "no_cec", "cec")
    assert best == "aux"  # the best val of those at or above the bar, not pool's higher val
    assert lines[-1] == "decision: aux" and lines[2].startswith("pool: touch swap +0.100 (below")
    worse = [r for r in rows if r["variant"] != "aux"] + [row("aux", 0, 0.40, 0.10)]
    assert mod.decide(worse, "no_cec", "cec")[0] == "wide"
    behind = [r for r in rows if r["variant"] in ("no_cec", "cec")] + [row("x", 0, 0.50, 0.20)]
    best, lines = mod.decide(behind, "no_cec", "cec")
    assert best is None and lines[-1] == "decision: no remedy"  # keeps touch, val behind cec
    with pytest.raises(SystemExit, match="no cells of variant 'none'"):
        mod.decide(rows, "none", "cec")


def test_modality_curves_collect_epoch_rows_and_average_seeds_by_hand(tmp_path, load_benchmark):
    mod = load_benchmark("modality_curves")
    for seed, att in ((0, [0.5, 0.2]), (1, [0.5, 0.4])):
        run = tmp_path / "runs" / f"seed{seed}" / "cec-0123abcd"
        run.mkdir(parents=True)
        lines = [{"stage": "train", "step": 3, "train_loss": 1.0}]  # a step row: skipped
        lines += [
            {"epoch": e, "val_accuracy": 0.5, "attention_touch": a, "grad_ratio_touch_vision": 2.0}
            for e, a in enumerate(att)
        ]
        (run / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines))
    (tmp_path / "runs" / "seed0" / "s1-abc").mkdir()  # Stage 1: no metrics read
    rows = mod.collect(tmp_path)
    assert len(rows) == 4 and {r["variant"] for r in rows} == {"cec"}
    assert mod.curves(rows, "attention_touch")["cec"] == [
        (0, 0.5, 0.5, 0.5),
        (1, pytest.approx(0.3), 0.2, 0.4),
    ]
    assert mod.curves(rows, "val_accuracy")["cec"][1] == (1, 0.5, 0.5, 0.5)


def test_stage1_loss_reads_the_last_pretrain_epoch_against_chance(tmp_path, load_benchmark):
    mod = load_benchmark("stage1_loss")
    run = tmp_path / "study" / "runs" / "seed3" / "s1-abc"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("contrastive:\n  batch_size: 16\n")
    rows = [
        {"stage": "dino", "epoch": 0, "step": 2, "train_loss": 9.0, "epochs_run": 1},
        {"stage": "pretrain", "epoch": 0, "step": 4, "train_loss": 3.7, "epochs_run": 1},
        {"stage": "pretrain", "epoch": 1, "step": 8, "train_loss": 3.1, "epochs_run": 2},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "study" / "runs" / "seed3" / "no_cec-def").mkdir()  # a Stage-2 run: not read
    got = mod.stage1_runs(tmp_path / "study")
    no_val = {key: "" for key in mod.VAL_FIELDS}
    assert set(mod.VAL_FIELDS) == {"val_nt_xent", "val_chance", "val_top1", "val_label_top1",
                                   "val_label_chance", "val_perm_p", "val_captured",
                                   "val_label_captured", "not_trained"}  # fmt: skip
    assert got == [{
        "out": "study", "seed": 3, "run": "s1-abc", "batch_size": 16, "steps": 8, "epochs": 2,
        "first_loss": 3.7, "last_loss": 3.1, "chance": round(math.log(31), 3), **no_val,
    }]  # fmt: skip
    # a `convitac pretrain` run with Stage 1's val score: read from its last epoch, and marked
    single = tmp_path / "budget" / "e5"
    single.mkdir(parents=True)
    (single / "config.yaml").write_text("contrastive:\n  batch_size: 8\nrun:\n  seed: 7\n")
    (single / "contrastive_encoder.safetensors").write_bytes(b"")
    chance = math.log(79)
    rows = [
        {"stage": "pretrain", "step": 3, "train_loss": 2.9, "epochs_run": 1,
         "val_nt_xent": 4.0, "val_nt_xent_chance": chance, "val_top1": 0.05},
        {"stage": "pretrain", "step": 6, "train_loss": 2.5, "epochs_run": 2,
         "val_nt_xent": 4.3, "val_nt_xent_chance": chance, "val_top1": 0.0125,
         "val_label_top1": 0.3, "val_label_chance": 0.125, "val_perm_p": 0.2,
         "val_label_captured": 0.2},
    ]  # fmt: skip
    (single / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (got,) = mod.stage1_runs(tmp_path / "budget")
    assert (got["seed"], got["run"], got["steps"], got["last_loss"]) == (7, "e5", 6, 2.5)
    assert (got["val_nt_xent"], got["val_chance"], got["val_top1"]) == (4.3, 4.369, 0.0125)
    assert got["not_trained"] is True and got["val_perm_p"] == 0.2  # p > 0.01
    assert (got["val_label_top1"], got["val_label_chance"]) == (0.3, 0.125)
    assert got["val_label_captured"] == 0.2
    rows[-1]["val_nt_xent"], rows[-1]["val_perm_p"] = 3.5, 0.001
    (single / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert mod.stage1_runs(tmp_path / "budget")[0]["not_trained"] is False
    curves = mod.stage1_curves(tmp_path / "budget")
    assert [(c["epoch"], c["val_nt_xent"], c["val_top1"]) for c in curves] == [
        (1, 4.0, 0.05),
        (2, 3.5, 0.0125),
    ]
    assert mod.stage1_curves(tmp_path / "study") == []  # no val score logged there
    mod.plot_curves(curves, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_stage1_line_gives_the_same_label_share_and_explains_a_share_above_the_ceiling():
    from convitac.experiments.stats import stage1_alignment

    rows = [
        {"seed": s, "stage1_val_nt_xent": 7.2 - s / 10, "stage1_val_perm_p": 0.001,
         "stage1_val_captured": c, "stage1_val_label_captured": lab}
        for s, c, lab in ((0, 1.83, 0.72), (1, 0.9, 0.5))
    ]  # fmt: skip
    (line, _) = stage1_alignment(rows + rows)  # each encoder counted once
    assert "Stage 1 on val (2 encoders): 2 of 2 align" in line
    assert "range 90% to 183%" in line and "same-label top-1's: mean 61%, range 50% to 72%" in line
    assert "above 100% pairs frames on what both show of the one press" in line
    (below, _) = stage1_alignment([dict(r, stage1_val_captured=0.5) for r in rows])
    assert "above 100%" not in below


def test_stage1_line_at_a_world_that_shares_nothing_gives_no_share_but_the_loss_below_chance():
    """At `shared none` the encoders align on what both frames show of the press (p 0.001) and
    no ceiling exists; rows stored before that was caught carry a label share of rounding errors
    (1.7e6), which the line leaves out."""
    from convitac.experiments.stats import stage1_alignment

    rows = [
        {"seed": s, "stage1_val_nt_xent": nt, "stage1_val_nt_xent_chance": 8.4782,
         "stage1_val_perm_p": 0.001, "stage1_val_captured": "", "stage1_val_label_captured": lab}
        for s, nt, lab in ((0, 7.5813, 1714195.6418), (1, 7.5979, ""))
    ]  # fmt: skip
    (line, _) = stage1_alignment(rows)
    assert "2 of 2 align" in line and "same-label" not in line and "ceiling" not in line
    lo, hi = 1 - 7.5979 / 8.4782, 1 - 7.5813 / 8.4782
    assert f"val NT-Xent {(lo + hi) / 2:.1%} below chance (range {lo:.1%} to {hi:.1%})" in line
