"""``python -m uq4r.predict ...``: the same as ``uq4r predict ...``."""

import sys

from uq4r.predict.cli import main

sys.exit(main())
