"""One study cell's key and result bytes, to show that a refactor of the training path changed
no behaviour: run it before and after, and compare the two lines.

    python benchmarks/cell_bytes.py [--variants no_cec cec ...] [--out DIR]

For each variant, a 2-epoch study cell on the tiny demo world (seed 0) is trained, and the script
prints its cell key and the SHA-256 of its stored result with the timing fields (``wall_s``,
``stage1_s``) left out: those are the only bytes that may differ between two runs of the same code.
Every other number (val, test, reliance, best epoch, parameter counts) must match to the bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path

from convitac.config import DEMO_QUICK, build_config
from convitac.experiments.study import run_study

TIMING = ("wall_s", "stage1_s")
# the plain paths and the remedies' (modality dropout, aux heads, OGM-GE in one cell)
VARIANTS = [
    "no_cec",
    "cec",
    "remedies:train.modality_dropout=0.3,train.aux_heads=0.5,train.ogm_alpha=0.5",
]
TINY = {**DEMO_QUICK, "synthetic.num_samples": 192, "run.progress": "false", "train.epochs": 2}


def cell_digests(out: Path, variants: list[str]) -> dict[str, tuple[str, str]]:
    """variant -> (cell key, sha256 of the result without timing fields)."""
    cfg = build_config(None, TINY)
    res = run_study(cfg, variants, [0], out, progress=False)
    digests = {}
    for row in res["rows"]:
        stored = json.loads((out / "cells" / f"{row['cell']}.json").read_text())
        kept = {k: v for k, v in sorted(stored.items()) if k not in TIMING}
        blob = json.dumps(kept, sort_keys=True).encode()
        digests[row["variant"]] = (row["cell"], hashlib.sha256(blob).hexdigest())
    return digests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument(
        "--out", type=Path, default=None, help="keep the study here (default: a temp dir)"
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        digests = cell_digests(out, args.variants)
    print("| variant | cell key | result sha256 (timings left out) |")
    print("|---|---|---|")
    for v, (key, digest) in digests.items():
        print(f"| {v} | {key} | {digest} |")


if __name__ == "__main__":
    main()
