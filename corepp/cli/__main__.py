"""``python -m corepp.cli COMMAND ...``: the same entry point as the ``corepp`` console script."""

import sys

from corepp.cli import main

sys.exit(main())
