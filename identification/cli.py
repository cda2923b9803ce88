"""The ``mecanum-jax`` command line (``identification.cli:main``, the installed script).

The commands live in :mod:`identification.commands`, one module each; this module keeps
the entry point and the names that callers imported from it.
"""

from __future__ import annotations

import sys

from .commands import build_parser, main
from .commands._common import FIT_STEP, UserError
from .commands._common import load_log as _load_log

__all__ = ["FIT_STEP", "UserError", "build_parser", "main", "_load_log"]

if __name__ == "__main__":
    sys.exit(main())
