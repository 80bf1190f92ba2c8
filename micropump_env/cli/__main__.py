"""``python -m micropump_env.cli``: the console script."""

import sys

from . import main

__all__: list[str] = []

sys.exit(main())
