"""``python -m mitsuba_trilinear.cli``: the ``mitsuba-trilinear`` command."""

import sys

from .main import main

sys.exit(main())
