"""``python -m services.up``: see ``services.up``."""

import sys

from services.up.cli import main

sys.exit(main())
