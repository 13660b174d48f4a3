"""Atomic file writes: a temp file beside the target, fsync, then ``os.replace``.

A reader (or a run killed half-way) sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import torch


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Opens a temp file beside ``path`` for writing; on a clean exit it is fsynced and renamed over
    ``path`` (mode 0644), on an error it is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=1) + "\n")


def torch_save(obj: Any, path: str | os.PathLike) -> None:
    with atomic_open(path) as f:
        torch.save(obj, f)


def save_figure(fig, path: str | os.PathLike) -> None:
    """Writes a matplotlib figure as a PNG and closes it."""
    import warnings

    import matplotlib.pyplot as plt

    with warnings.catch_warnings(), atomic_open(path) as f:
        warnings.simplefilter("ignore", UserWarning)  # tight_layout's complaints about small panels
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def fsync_dir(path: str | os.PathLike) -> None:
    """Makes a rename or a new entry in the folder ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
