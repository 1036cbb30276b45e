"""Which run the services serve: the learner names it, the others follow.

The learner's liveliness token is ``vilta/alive/learner/{run_id}``: its id is the run's id (``RUN_ID``,
or the name the learner gives a run without one, or the resumed run's). That token is the run's
announcement. It is there for as long as the learner lives, and a session that declares a liveliness
subscriber with history sees it whenever it joins, so the editor, started before or after the
learner, writes its edit log into that run's folder::

    learner:  bus.declare_alive("learner", run_id)          # vilta/alive/learner/<run_id>
    editor:   liveliness().declare_subscriber(LEARNER_ALIVE, on_sample, history=True)
              run_id = run_id_of(str(sample.key_expr))      # None: not a usable run id
              log = run_edit_log(runs_dir, run_id)          # <runs_dir>/<run_id>/edits.jsonl
"""

from __future__ import annotations

import re
from pathlib import Path

from proto.keys import alive_key

LEARNER_ALIVE = alive_key("learner", "*")
"""The learner's liveliness token, whatever its run: ``vilta/alive/learner/*``."""
RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
"""What a run id may be: one folder name (letters, digits, ``_``, ``.``, ``-``; not ``.`` or ``..``)."""
EDIT_LOG = "edits.jsonl"
"""The edit log's name in a run's folder."""


def is_run_id(ident: str) -> bool:
    """Whether ``ident`` is a usable run id (:data:`RUN_ID`)."""
    return bool(RUN_ID.match(ident)) and ident not in {".", ".."}


def run_id_of(key: str) -> str | None:
    """The run id a learner's token ``vilta/alive/learner/<run_id>`` announces; ``None`` for another key
    or an id that is not one folder name (nothing is written outside the runs folder)."""
    prefix = LEARNER_ALIVE.removesuffix("*")
    if not key.startswith(prefix):
        return None
    ident = key[len(prefix) :]
    return ident if is_run_id(ident) else None


def run_edit_log(runs_dir: Path, run_id: str) -> Path:
    """Where a run's edit log lives: ``<runs_dir>/<run_id>/edits.jsonl``."""
    if not is_run_id(run_id):
        raise ValueError(f"run id {run_id!r} is not one folder name (letters, digits, '_', '.', '-')")
    return runs_dir / run_id / EDIT_LOG
