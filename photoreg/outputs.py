"""A command's output files written as one set: into a temporary folder beside them, then moved in.

Each file of a set (an OBJ with its MTL and pages, a render's image and its index map, a report) is
only useful with the others. :func:`output_set` gives a temporary folder inside the output folder; when
the block ends, every destination is checked first (a folder or other non-file in the way stops the
set before any file is moved), then the files are moved in by rename, the report last (its presence
says the set is complete). On an error nothing of the set is moved and the temporary folder goes.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError

__all__ = ["output_set", "publish_files"]


def publish_files(tmp: Path, out: Path, last: tuple[str, ...] = ("report.json",)) -> list[Path]:
    """Move every file of ``tmp`` into ``out`` (those named in ``last`` at the end); returns the new paths."""
    files = sorted(Path(tmp).iterdir(), key=lambda p: (p.name in last, p.name))
    blocked = [out / f.name for f in files if (out / f.name).exists() and not (out / f.name).is_file()]
    if blocked:
        raise InputError(f"cannot write {', '.join(b.name for b in blocked)}: a folder (or other non-file) of that "
                         "name is in the way; nothing of this output was written", path=blocked[0])
    done = []
    for f in files:
        try:
            os.replace(f, out / f.name)
        except OSError as e:
            raise InputError(f"cannot write file: {e.strerror or e}"
                             + (f" ({len(done)} of {len(files)} files of this output were written)" if done else ""),
                             path=out / f.name) from None
        done.append(out / f.name)
    return done


@contextmanager
def output_set(out, label: str = "out", last: tuple[str, ...] = ("report.json",)) -> Iterator[Path]:
    """``with output_set(out) as tmp:`` write the files into ``tmp``; they are moved into ``out`` at the end."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder: {e.strerror or e}", path=out) from None
    tmp = out / f".tmp-{label}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
    except OSError as e:
        raise InputError(f"cannot write into the output folder: {e.strerror or e}", path=out) from None
    try:
        yield tmp
        publish_files(tmp, out, last)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
