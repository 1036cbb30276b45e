"""``python -m learner``: settings from the environment (STEPS, OBS, DEVICE, ...; see learner.config)."""

from __future__ import annotations

import logging
import sys

from learner.config import load_settings
from learner.process import LearnerProcess
from proto.bus import open_bus
from proto.logs import setup_logging

log = logging.getLogger("learner")


def main() -> int:
    setup_logging()
    try:
        settings, run_config = load_settings()
    except ValueError as err:  # a bad setting or config: say what, before opening anything
        log.error("learner: %s", err)
        return 2
    bus = open_bus()  # ZENOH_MODE / ZENOH_CONNECT / ...
    try:
        return LearnerProcess(settings, run_config, bus).run()
    finally:
        bus.close()  # a process that never closes its session can hang at exit


if __name__ == "__main__":
    sys.exit(main())
