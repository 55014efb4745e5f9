"""``convitac demo``: the whole method on the synthetic world, in a few minutes on a CPU.

Stage 1 pretrains the contrastive encoder once on the training objects; then, for every task,
ConViTac is trained with CEC (vision+touch conditioning) and the same network without it (same
data, schedule and initial weights of the shared parts); each keeps its best epoch on the val
objects and is tested once, on the test objects, and one table compares them. This is one seed:
``convitac study`` repeats the comparison, with controls, over several.
"""

from __future__ import annotations

import copy
import csv
import time
from pathlib import Path
from typing import Any

from convitac.config import DEMO_QUICK as QUICK
from convitac.config import TASKS, Config, override
from convitac.data import create_dataset, world_from_config
from convitac.engine.pretrain import pretrain
from convitac.engine.train import train
from convitac.errors import UserError
from convitac.viz.contact_sheet import contact_sheet

COLUMNS = [
    "task",
    "classes",
    "chance",
    "val_no_cec",
    "val_cec",
    "acc_no_cec",
    "acc_cec",
    "f1_no_cec",
    "f1_cec",
    "params_mib_no_cec",
    "params_mib_cec",
    "samples_s_no_cec",
    "samples_s_cec",
]


def format_table(rows: list[dict[str, Any]]) -> str:
    head = [
        "task",
        "classes",
        "chance",
        "val acc w/o / CEC",
        "acc w/o CEC",
        "acc CEC",
        "F1 w/o CEC",
        "F1 CEC",
        "params MiB w/o / CEC",
        "infer samples/s w/o / CEC",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['classes']} | {r['chance']:.3f} | {r['val_no_cec']:.3f} / {r['val_cec']:.3f} | "
            f"{r['acc_no_cec']:.3f} | {r['acc_cec']:.3f} | "
            f"{r['f1_no_cec']:.3f} | {r['f1_cec']:.3f} | {r['params_mib_no_cec']:.2f} / {r['params_mib_cec']:.2f} | "
            f"{r['samples_s_no_cec']:.0f} / {r['samples_s_cec']:.0f} |"
        )
    return "\n".join(lines)


DEMO_TASKS = ("material", "grasp")  # the two that need more than touch; hardness and
# roughness are felt (touch alone reaches 1.0): `convitac demo --tasks material hardness ...`


def run_demo(
    cfg: Config, out_dir: Path, quick: bool = False, tasks: tuple[str, ...] = DEMO_TASKS
) -> int:
    t_start = time.perf_counter()
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise UserError(f"unknown task(s) {unknown}; tasks are {TASKS}")
    cfg = copy.deepcopy(cfg)
    if quick:
        for k, v in QUICK.items():
            override(cfg, k, v)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg.run.out_dir = str(out_dir)
    cfg.run.overwrite = True  # `convitac demo` reruns replace the previous demo in --out
    world = world_from_config(cfg.data, cfg.synthetic)
    print(world.summary())
    t0 = time.perf_counter()
    splits = create_dataset(cfg)
    n = sum(len(s) for s in splits.values())
    print(
        f"generated {n} samples in {time.perf_counter() - t0:.1f}s: "
        + ", ".join(f"{k} {len(v)} ({len(set(v.object_ids))} objects)" for k, v in splits.items())
    )
    sheet = contact_sheet(
        splits["train"], out_dir / "contact_sheet.png", material_names=world.materials.names
    )
    print(f"contact sheet: {sheet}")

    cfg.run.name = "pretrain"
    stage1 = pretrain(cfg, splits)
    rows = []
    for task in tasks:
        row: dict[str, Any] = {"task": task}
        for tag, cond in (("no_cec", "none"), ("cec", "both")):
            c = copy.deepcopy(cfg)
            c.data.task = task
            c.model.conditioning = cond
            c.run.name = f"train-{task}-{tag}"
            res = train(c, stage1["encoder"] if cond != "none" else None, splits)
            m = res["test"]
            row.update(
                {
                    f"val_{tag}": res["val"]["accuracy"] if res["val"] else float("nan"),
                    f"acc_{tag}": m["accuracy"],
                    f"f1_{tag}": m["macro_f1"],
                    f"params_mib_{tag}": res["params_mib"],
                    f"samples_s_{tag}": m["samples_per_s"],
                }
            )
            row["chance"], row["classes"] = m["chance"], res["spec"]["num_classes"]
        rows.append(row)
        print(
            f"{task}: accuracy without CEC {row['acc_no_cec']:.3f}, with CEC {row['acc_cec']:.3f} (chance {row['chance']:.3f})"
        )
    table = format_table(rows)
    wall = time.perf_counter() - t_start
    print()
    print(
        f"ConViTac on the synthetic world (best epoch on val objects, test objects), {wall:.0f}s wall"
    )
    print(table)
    print(
        "\nThis is one seed: an anecdote. For the evidence (4 variants incl. controls x 5 seeds, "
        "trained to convergence, paired intervals; about 2 hours of cells on 2 CPU cores; "
        "docs/reports/study-v3.md):\n"
        "  convitac study --config study --variants no_cec,learned,random_frozen,cec --seeds 0 1 2 "
        f"3 4 --out {out_dir.parent / 'study'}"
    )
    (out_dir / "results.md").write_text(table + f"\n\nwall time: {wall:.0f}s\n")
    with (out_dir / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"results: {out_dir / 'results.md'}, {out_dir / 'results.csv'}")
    return 0
