"""Writing study results so that an interrupted run never leaves a file that
looks complete, and reading them back so that a damaged file is never taken
for a result.

Writing: every file is written atomically (:func:`si_mitsuba.files.atomic_write`:
a temporary name in the same folder, renamed into place), with the mode an
ordinary ``open`` would give it.

Reading: a JSON object written by :func:`write_json` carries a SHA-256 of
its content under :data:`CHECKSUM_KEY` (a canonical dump: sorted keys, no
spaces). :func:`read_json` checks it and leaves it out of what it returns;
a file that is not JSON, or whose checksum disagrees, raises
:class:`~si_mitsuba.errors.StudyError` naming the file. The studies read
their saved results through :func:`read_json_or_none`, which turns such a
file into a warning naming it and ``None``, so the result is recomputed
instead of every rerun failing.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StudyError
from ..files import atomic_write

CHECKSUM_KEY = "_sha256"
"""The entry of a JSON object that holds the SHA-256 of the rest of it."""


class StudyWarning(UserWarning):
    """A saved result that could not be used (damaged, or written for other
    settings) and is recomputed; the message names the file."""


def warn(message: str) -> None:
    """Issue a :class:`StudyWarning` (shown once per message by default)."""
    warnings.warn(message, StudyWarning, stacklevel=3)


# ------------------------------------------------------------ JSON with a checksum


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def digest(data: Any) -> str:
    """SHA-256 of ``data``'s canonical JSON (sorted keys, no spaces, numpy
    converted): the same for ``data`` and for what a JSON round trip of it
    gives back, so it identifies a result and a setting alike."""
    text = json.dumps(_jsonable(data), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def write_json(path: Path | str, data: Any) -> Path:
    """Atomically write ``data`` (numpy arrays allowed) as indented JSON; an
    object gets its checksum (:data:`CHECKSUM_KEY`)."""
    data = _jsonable(data)
    if isinstance(data, dict):
        data = {k: v for k, v in data.items() if k != CHECKSUM_KEY}
        data[CHECKSUM_KEY] = digest(data)
    text = json.dumps(data, indent=1)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path: Path | str) -> Any:
    """The JSON at ``path`` with its checksum checked and left out; a file
    that cannot be read, is not JSON or fails its checksum raises
    :class:`StudyError` naming the file (a missing one: ``FileNotFoundError``)."""
    path = Path(path)
    text = path.read_text()
    try:
        data = json.loads(text)
    except ValueError as e:
        raise StudyError(f"{path} is not valid JSON ({e}): a damaged or truncated file") from None
    if isinstance(data, dict) and CHECKSUM_KEY in data:
        recorded = data.pop(CHECKSUM_KEY)
        if recorded != digest(data):
            raise StudyError(f"{path} fails its checksum: its content was changed or damaged")
    return data


def read_json_or_none(path: Path | str) -> Any | None:
    """The JSON at ``path`` (:func:`read_json`), or ``None`` when the file is
    missing, or damaged (with a :class:`StudyWarning` naming it): how a study
    reads a saved result it recomputes when it cannot use it."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return read_json(path)
    except (StudyError, OSError, UnicodeDecodeError) as e:
        warn(f"{e}; recomputing it")
        return None


def read_json_if(path: Path | str, settings: Any) -> Any | None:
    """The JSON at ``path`` if it exists, is readable and was written for
    ``settings`` (its ``"settings"`` entry, compared after a JSON round trip),
    else ``None``: how a study tells a result it may reuse from one it must
    recompute (a damaged file also warns, naming it)."""
    data = read_json_or_none(path)
    same = json.loads(json.dumps(_jsonable(settings)))
    return data if isinstance(data, dict) and data.get("settings") == same else None


def save_figure(fig, path: Path | str, dpi: int = 110) -> Path:
    """Atomically save a matplotlib figure as PNG and close it."""
    import matplotlib.pyplot as plt

    out = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight"))
    plt.close(fig)
    return out
