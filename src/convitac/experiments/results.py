"""One reader of the CSVs that ``study``, ``tables`` and the benchmarks write, keeping each column's type.

``csv`` gives every value back as a string, and the writers store Python values as ``str`` does:
``True``/``False`` for a mark such as ``stage1_not_trained``, ``""`` for a missing value, digits
for counts and seeds, and free text for names. :func:`read_rows` turns a column back into what
it held: ``bool`` when its every value is ``True`` or ``False``, ``int`` when every value is an
integer, ``float`` when every value is a number (``nan`` and ``inf`` included), and ``str``
otherwise; a missing value (``""`` or ``None``) is ``None`` in any column. The type is decided
per column over the whole file, so a column of hashes that happen to be all digits in one row
stays text, and the caller names the columns that are text whatever they hold (``strings``). In
those named columns only ``""`` is missing: ``None`` there is a name (Table IV's row without
conditioning), not a value left out.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from convitac.errors import DataError

MISSING = ("", "None")
# columns that are names whatever their values look like
TEXT_COLUMNS = frozenset(
    {"variant", "model", "task", "cell", "key", "row", "name", "family", "space", "path", "kind"}
)


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def column_type(values: Iterable[str]) -> type:
    """The type a column's non-missing string values all fit: bool, int, float or str."""
    present = [v for v in values if v not in MISSING]
    if not present:
        return str
    if all(v in ("True", "False") for v in present):
        return bool
    numbers = [_number(v) for v in present]
    if any(x is None for x in numbers):
        return str
    if all(x is not None and math.isfinite(x) and x.is_integer() and "." not in v and "e" not in
           v.lower() for x, v in zip(numbers, present, strict=True)):  # fmt: skip
        return int
    return float


def _convert(text: str, kind: type) -> Any:
    if text in MISSING:
        return None
    if kind is bool:
        return text == "True"
    if kind is int:
        return int(text)
    if kind is float:
        return float(text)
    return text


def read_rows(path: str | Path, strings: Iterable[str] = ()) -> list[dict[str, Any]]:
    """The rows of the CSV at ``path``, each column converted to its type (see the module);
    ``strings`` are columns kept as text beside :data:`TEXT_COLUMNS`."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            fields = list(reader.fieldnames or [])
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    text = TEXT_COLUMNS | set(strings)
    kinds = {k: str if k in text else column_type(r.get(k) or "" for r in rows) for k in fields}
    return [
        {k: (r.get(k) or None) if k in text else _convert(r.get(k) or "", kinds[k]) for k in fields}
        for r in rows
    ]
