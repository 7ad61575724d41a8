"""``python -m hapg`` is the ``hapg`` command."""

import sys

from hapg.cli import main

sys.exit(main())
