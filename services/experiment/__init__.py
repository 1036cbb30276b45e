"""``make experiment CONFIGS=sac,vilta-x2,vilta,cat SEEDS=3 STEPS=<budget>``: train, evaluate, report.

For every named configuration and seed it trains one run (``make train CONFIG=<c> SEED=<s>`` with
``RUN_ID=exp-<name>-<c>-s<s>`` under ``RUNS_DIR``, on the training map ``town-a``), then keeps the
run's small artefacts where they can be committed, evaluates the run from them, and rebuilds the
report after every run::

    reports/experiments/<name>.md                      the report (table, curves, budget, cost, ...)
    reports/experiments/<name>/learning_curves.png
    reports/experiments/<name>/results.{md,csv,json}   every run's episodes, one table
    reports/experiments/<name>/runs/<run>/             one finished run, small enough to commit:
        config.json summary.json metrics.jsonl policy.bin   (never replay buffers or checkpoints)
        usage.json          its edit log digested: edits by status, recorded and estimated VLM tokens
        provenance.json     where and with what it was trained (hardware, torch, commit, backend)
        eval/results.json   its evaluation (also .md, .csv); ``make eval RUN=<this folder>`` redoes it

A run whose artefacts are there is neither trained nor copied again; its evaluation is reused when
it was made with the same settings (maps, episodes, duration, routes, editor backend), else redone
from ``policy.bin``. So a later session, on another machine, carries on where the last one stopped,
and ``REPORT_ONLY=1`` rebuilds the report from what is committed. An interrupted training resumes
from its checkpoint in ``RUNS_DIR``.

The package's rooms: :mod:`.plan` (which runs, which are done), :mod:`.artefacts` (a run's committed
files, its evaluation, its edit log's cost), :mod:`.stats` (differences against the seeds' spread),
:mod:`.report` (the markdown report), :mod:`.cli` (``python -m services.experiment``).
"""

from services.experiment.artefacts import (
    EXAMPLE_PRICES,
    collect,
    evaluate_run,
    evaluated,
    hardware,
    load_artefacts,
    training_wall,
)
from services.experiment.plan import PlannedRun, has_end_files, reached_budget
from services.experiment.report import build_report

__all__ = [
    "EXAMPLE_PRICES",
    "PlannedRun",
    "build_report",
    "collect",
    "evaluate_run",
    "evaluated",
    "hardware",
    "has_end_files",
    "load_artefacts",
    "reached_budget",
    "training_wall",
]
