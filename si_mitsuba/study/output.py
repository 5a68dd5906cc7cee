"""Writing study results so that an interrupted run never leaves a file that
looks complete: every file is written to a temporary name in the same folder
and renamed into place (an atomic step on POSIX file systems)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np


def atomic_write(path: Path | str, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_json(path: Path | str, data: Any) -> Path:
    """Atomically write ``data`` (numpy arrays allowed) as indented JSON."""
    text = json.dumps(_jsonable(data), indent=1)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path: Path | str) -> Any:
    return json.loads(Path(path).read_text())


def read_json_if(path: Path | str, settings: Any) -> Any | None:
    """The JSON at ``path`` if it exists, is readable and was written for
    ``settings`` (its ``"settings"`` entry, compared after a JSON round trip),
    else ``None``: how a study tells a result it may reuse from one it must
    recompute."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = read_json(path)
    except (ValueError, OSError):
        return None                      # unreadable: recompute
    same = json.loads(json.dumps(_jsonable(settings)))
    return data if isinstance(data, dict) and data.get("settings") == same else None


def save_figure(fig, path: Path | str, dpi: int = 110) -> Path:
    """Atomically save a matplotlib figure as PNG and close it."""
    import matplotlib.pyplot as plt

    out = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight"))
    plt.close(fig)
    return out
