"""``python -m uq4r.sweep``: the sweep CLI (and the ``_worker`` sub-command each run's process executes)."""

from __future__ import annotations

import sys

from uq4r.sweep.cli import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
