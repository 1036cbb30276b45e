"""``python -m services.experiment``: see :mod:`services.experiment.cli`."""

from services.experiment.cli import main

raise SystemExit(main())
