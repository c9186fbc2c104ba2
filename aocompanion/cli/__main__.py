"""``python -m aocompanion.cli``: the ``aoc`` command."""

import sys

from aocompanion.cli import main

sys.exit(main())
