"""``python -m telecath.cli``: the same entry point as the ``telecath`` script."""

import sys

from telecath.cli import main

sys.exit(main())
