"""The results store of ``study`` and ``tables``: one file per finished cell, claims before work.

Layout under the experiment's ``--out``::

    cells/<key>.json     one finished cell (its result row), written to a temporary file and
                         renamed into place, so a reader sees a whole file or none
    claims/<key>.claim   who is computing the cell: host, pid, start time (written whole to a
                         temporary file, then hard-linked to its name: exclusive and never
                         seen half-written)

Why files and not SQLite in WAL mode: WAL needs shared memory between the writers, which network
filesystems (where a cluster's ``--out`` usually lives) do not provide, and SQLite's own
documentation warns against its locking there; a rename within one directory and an exclusive
create are atomic on local and network filesystems alike. A cell's key is the hash of everything
its result depends on, so two configurations never share a cell.

A pretraining cell's ``path`` (its encoder's weights, under ``runs/``) is written relative to the
store's folder and read back joined to it (:meth:`ResultStore.put`, :meth:`ResultStore.get`): the
cells name no machine's folder, and a store copied elsewhere finds its weights where they went.
A row written before names its weights as the command was given them (absolute, or relative to
its working directory), and is read that way.

A claim older than ``stale_after`` seconds, or one whose owner process is gone (same host), is
taken over: a worker killed mid-cell leaves its cell to the next. A damaged cell file (a partial
copy, a disk error) is reported by :meth:`ResultStore.damaged` and treated as missing, so the
cell is computed again instead of crashing the reader.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

STALE_AFTER_S = 6 * 3600.0  # a claim this old is abandoned, whoever holds it
UNREADABLE_GRACE_S = 60.0  # an unreadable claim older than this is damage, not a writer at work


class ResultStore:
    """Cells of one experiment directory (see the module docstring)."""

    def __init__(self, root: str | Path, stale_after: float = STALE_AFTER_S) -> None:
        self.root = Path(root)
        self.cells = self.root / "cells"
        self.claims = self.root / "claims"
        self.cells.mkdir(parents=True, exist_ok=True)
        self.claims.mkdir(parents=True, exist_ok=True)
        self.stale_after = stale_after
        self._damaged: dict[str, str] = {}

    # ---- reading ----------------------------------------------------------------------------
    def get(self, key: str) -> dict[str, Any] | None:
        """The finished cell ``key``, or ``None`` (absent or damaged: it will be recomputed)."""
        path = self.cells / f"{key}.json"
        try:
            row = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
            self._damaged[key] = f"{path}: {type(e).__name__}: {e}"
            return None
        if not isinstance(row, dict) or row.get("cell") != key:
            self._damaged[key] = f"{path}: not a result of cell {key}"
            return None
        self._damaged.pop(key, None)  # repaired since (recomputed by another worker)
        weights = row.get("path")
        if isinstance(weights, str) and weights and not Path(weights).is_absolute():
            row["path"] = self._resolve(weights)
        return row

    def _resolve(self, path: str) -> str:
        """A row's relative ``path``: joined to the store's folder, as :meth:`put` writes it; a
        row written before that named it relative to its working directory, which is taken
        where only that one exists (the store's own machine, run from the same directory)."""
        mine = self.root / path
        if not mine.exists() and Path(path).exists():
            return path
        return str(mine)

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None

    def rows(self) -> dict[str, dict[str, Any]]:
        """Every readable cell, by key (damaged ones are left out and listed by :meth:`damaged`)."""
        out = {}
        for path in sorted(self.cells.glob("*.json")):
            row = self.get(path.stem)
            if row is not None:
                out[path.stem] = row
        return out

    def damaged(self) -> dict[str, str]:
        """Cells whose file could not be read, with why (found by the reads so far)."""
        return dict(self._damaged)

    # ---- writing ----------------------------------------------------------------------------
    def put(self, key: str, row: dict[str, Any]) -> Path:
        """Write cell ``key`` atomically (temporary file in the same folder, then rename); its
        ``path`` is written relative to the store's folder (:meth:`relative`)."""
        row = {**row, "cell": key}
        if isinstance(row.get("path"), str | Path) and str(row["path"]):
            row["path"] = self.relative(row["path"])
        path = self.cells / f"{key}.json"
        tmp = self._private(self.cells, key, "tmp")
        with tmp.open("w") as fh:
            fh.write(json.dumps(row, indent=1, default=str))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        self._damaged.pop(key, None)
        return path

    def relative(self, path: str | Path) -> str:
        """``path`` (absolute, or relative to the working directory) relative to the store's
        folder, as :meth:`get` reads it back: ``..`` steps where it lies outside, absolute only on
        another drive (Windows), which no relative path reaches."""
        p = Path(path)
        if not p.is_absolute():
            p = Path.cwd() / p  # as the writer named it: relative to its working directory
        root = Path.cwd() / self.root
        for a, b in ((p, root), (p.resolve(), root.resolve())):
            try:
                return a.relative_to(b).as_posix()
            except ValueError:
                continue
        try:
            return Path(os.path.relpath(p, root)).as_posix()
        except ValueError:
            return str(p)

    # ---- claims -----------------------------------------------------------------------------
    def _claim_file(self, key: str) -> Path:
        return self.claims / f"{key}.claim"

    @staticmethod
    def _private(folder: Path, key: str, suffix: str) -> Path:
        """A hidden name of ``key`` in ``folder`` that only this process uses."""
        return folder / f".{key}.{socket.gethostname()}.{os.getpid()}.{suffix}"

    def _owner(self) -> dict[str, Any]:
        return {"host": socket.gethostname(), "pid": os.getpid()}

    def _stale(self, text: str, age: float) -> bool:
        """Whether a claim with this content, last written ``age`` seconds ago, is abandoned."""
        try:
            owner = json.loads(text)
        except json.JSONDecodeError:
            # a claim is written whole before it gets its name, so an unreadable one is damage;
            # still, give a writer on a filesystem without hard links time to finish
            return age > UNREADABLE_GRACE_S
        if time.time() - float(owner.get("time", 0)) > self.stale_after:
            return True
        if owner.get("host") == socket.gethostname():
            try:
                os.kill(int(owner["pid"]), 0)  # signal 0: does the process exist?
            except ProcessLookupError:
                return True
            except (PermissionError, KeyError, ValueError):
                return False
        return False

    def _create(self, tmp: Path, path: Path) -> bool:
        """Give the whole claim ``tmp`` the name ``path`` unless a claim has it (atomic)."""
        try:
            os.link(tmp, path)  # fails if path exists, and path never exists half-written
            return True
        except FileExistsError:
            return False
        except OSError:  # a filesystem without hard links: exclusive create, then write
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "w") as fh:
                fh.write(tmp.read_text())
            return True

    def _take_over(self, key: str, path: Path) -> bool:
        """Remove the claim at ``path`` if it is stale; False when a live process holds it.

        Two workers may judge the same claim stale at once. Each moves it aside under its own name
        and checks that what it moved is what it judged (the same content: a claim holds its
        owner and its start time): if a fresh claim had replaced it meanwhile, that claim is put
        back and this worker gives way.
        """
        try:
            judged, age = path.read_text(), time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return True  # released meanwhile
        if not self._stale(judged, age):
            return False
        tomb = self._private(self.claims, key, "stale")
        try:
            os.replace(path, tomb)
        except FileNotFoundError:
            return True  # another worker moved it first
        try:
            if tomb.read_text() != judged:  # a fresh claim: give it back
                self._create(tomb, path)
                return False
            return True
        finally:
            tomb.unlink(missing_ok=True)

    def try_claim(self, key: str) -> bool:
        """Claim ``key`` for this process; False when another live process holds it."""
        path = self._claim_file(key)
        tmp = self._private(self.claims, key, "tmp")
        tmp.write_text(json.dumps({**self._owner(), "time": time.time()}))
        try:
            for _ in range(3):
                if self._create(tmp, path):
                    return True
                if not self._take_over(key, path):
                    return False
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def holder(self, key: str) -> dict[str, Any] | None:
        """The live process that holds ``key``'s claim (``{"host", "pid", ...}``), or ``None``
        when nobody does or the claim is stale."""
        path = self._claim_file(key)
        try:
            text, age = path.read_text(), time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return None
        if self._stale(text, age):
            return None
        try:
            owner = json.loads(text)
        except json.JSONDecodeError:
            return {}
        return owner if isinstance(owner, dict) else {}

    def release(self, key: str) -> None:
        """Remove this process's claim of ``key`` (never another process's)."""
        path = self._claim_file(key)
        try:
            owner = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return
        if {k: owner.get(k) for k in ("host", "pid")} == self._owner():
            path.unlink(missing_ok=True)

    @contextmanager
    def claimed(self, key: str) -> Iterator[bool]:
        """``with store.claimed(key) as mine:`` compute the cell if ``mine``; released after."""
        mine = self.try_claim(key)
        try:
            yield mine
        finally:
            if mine:
                self.release(key)
