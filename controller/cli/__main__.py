"""``python -m controller.cli``: the tdcr command line."""

import sys

from controller.cli import main

sys.exit(main())
