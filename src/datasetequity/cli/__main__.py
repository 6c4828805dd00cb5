"""``python -m datasetequity.cli``."""

import sys

from . import main

sys.exit(main())
