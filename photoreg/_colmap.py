"""pycolmap, imported once for photoreg.

Importing pycolmap installs glog's failure signal handler, which turns a plain ``kill`` (SIGTERM, e.g.
``timeout``) into a stack dump of dozens of lines. The handler photoreg had before the import is put
back for SIGTERM (crash signals keep glog's handler).
"""

from __future__ import annotations

import signal

_before = signal.getsignal(signal.SIGTERM)

import pycolmap  # noqa: E402

try:
    signal.signal(signal.SIGTERM, _before if _before is not None else signal.SIG_DFL)
except ValueError:  # not the main thread: leave it
    pass

__all__ = ["pycolmap"]
