"""``python -m covrl`` is the ``covrl`` command."""

import sys

from covrl.cli import main

sys.exit(main())
