"""CEC along the shared-information axis: one ``convitac study`` per ``synthetic.shared`` level,
read together.

    python benchmarks/shared_axis.py runs/align-study/none runs/align-study/block \
        runs/align-study/most runs/align-study/all --out docs/results/alignment-study

Writes ``axis.csv``, ``axis.md`` and ``axis.png`` (:mod:`convitac.experiments.axis`): test
accuracy per level, what Stage 1 captured of each level's ceiling, and the hypotheses the
studies declared (or ``--hypotheses``) at every level and labelled share, Holm-adjusted as one
family. The studies must differ in ``synthetic.shared`` only. ``--label-fractions 0.025`` reads
every level at that labelled share only (a level whose study has run only some shares so far).
"""

from __future__ import annotations

import argparse
import sys

from convitac.errors import UserError
from convitac.experiments.axis import combine


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("studies", nargs="+", help="study directories, one per synthetic.shared level")
    ap.add_argument("--out", required=True, help="folder for axis.csv, axis.md, axis.png")
    ap.add_argument(
        "--hypotheses", nargs="+",
        help="A-B each, the Holm family at every level and labelled share (default: the ones "
        "the studies declared, the same at every level)",
    )  # fmt: skip
    ap.add_argument(
        "--label-fractions", nargs="+", type=float,
        help="read every level at these labelled shares only (default: all, which must be the "
        "same at every level); for a level whose study has run some of its shares so far",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        result = combine(args.studies, args.out, args.hypotheses, args.label_fractions)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(result["files"]["md"].read_text())
    for f in result["files"].values():
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
