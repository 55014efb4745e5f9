"""Paths as the result files record them: relative, so that a reader can rerun what they say.

``study.json``, ``best.json`` / ``best.yaml`` and the tables' ``README.md`` record the command that
made them, its storage and the configuration's files. Written as the machine saw them they named
its own folders (``/work/out/...``), which a reader's checkout does not have; they now name every
path relative to the project, the directory the command ran in, as a user there would type it
(``--out runs/tables``, ``sqlite:///runs/tune/tune.db``). A cell's weights are recorded relative to
its store's folder instead (:class:`~convitac.experiments.store.ResultStore`), so a store copied
elsewhere still finds them.

Only what is written down changes: the run itself keeps the paths it was given.
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path
from typing import Any

# an absolute path inside a command-line token: the whole token, or after "=" (``--a.b=/x``,
# ``KEY=/x``) or "," (a variant's ``name:k=v,k2=/x``), up to the next ","
_IN_TOKEN = re.compile(r"(^|[=,])(/[^,]*)")
_URL = re.compile(r"^(sqlite:///|journal:)(.*)$")
# an absolute path in free text: a "/" that starts a word (not the "/" of W/T/L, 0/0/3, a URL's
# "//"), then names joined by "/"; a storage URL's file after its "sqlite:///"
_IN_TEXT = re.compile(r"(?<![\w./~:-])/[\w.+~@%-]+(?:/[\w.+~@%=-]*)*|(?<=sqlite:///)/[^\s\"'`]+")


def relative_to_project(path: str | Path, project: str | Path | None = None) -> str:
    """``path`` relative to ``project`` (default: the working directory), as typed there.

    A relative path is returned unchanged (it already is); an absolute one outside the project
    gets ``..`` steps. Only a path on another drive than the project (Windows) stays absolute,
    since no relative path reaches it."""
    p = Path(path)
    if not p.is_absolute():
        return str(path)
    base = Path(project) if project is not None else Path.cwd()
    for a, b in ((p, base), (p.resolve(), base.resolve())):
        try:
            return a.relative_to(b).as_posix() or "."
        except ValueError:
            continue
    try:
        return Path(os.path.relpath(p, base)).as_posix()
    except ValueError:  # another drive
        return str(path)


def relative_storage(url: str, project: str | Path | None = None) -> str:
    """An Optuna storage URL with its file relative to the project (``sqlite:////abs/tune.db`` ->
    ``sqlite:///runs/tune.db``, ``journal:/abs/j.log`` -> ``journal:runs/j.log``); a server's URL
    (``postgresql://...``) is returned as given."""
    m = _URL.match(url)
    if m is None or not Path(m.group(2)).is_absolute():
        return url
    return m.group(1) + relative_to_project(m.group(2), project)


def relative_command(command: str | None, project: str | Path | None = None) -> str | None:
    """``command`` with every absolute path in its arguments relative to the project: a token that
    is one, a ``KEY=VALUE`` whose value is one, a storage URL's file. Quoting as :func:`shlex.join`
    writes it; a command that does not parse as a shell line is returned as given."""
    if command is None:
        return None
    try:
        tokens = shlex.split(command)
    except ValueError:
        return command

    def one(token: str) -> str:
        if _URL.match(token):
            return relative_storage(token, project)
        return _IN_TOKEN.sub(lambda m: m.group(1) + relative_to_project(m.group(2), project), token)

    return shlex.join(one(t) for t in tokens)


def relative_values(value: Any, project: str | Path | None = None) -> Any:
    """A copy of ``value`` (a configuration's dict, an overrides dict) with every string that is an
    absolute path relative to the project; other values as they are."""
    if isinstance(value, dict):
        return {k: relative_values(v, project) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(relative_values(v, project) for v in value)
    if isinstance(value, str | Path) and Path(value).is_absolute():
        return relative_to_project(value, project)
    return value


def relative_text(text: str, project: str | Path | None = None) -> str:
    """``text`` (a message that names files) with every absolute path in it relative to the
    project."""
    return _IN_TEXT.sub(lambda m: relative_to_project(m.group(0), project), text)
