"""``python -m flows.cli``: the ``nvsgrasp`` command."""

import sys

from flows.cli import main

sys.exit(main())
