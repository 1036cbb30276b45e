"""Benchmarks for ``make bench``: each suite returns dotted figure names -> numbers.

Speed claims are ratios measured side by side in one run (these machines are shared and noisy).
"""


class PartlyMeasured(RuntimeError):
    """A suite that failed part-way; ``figures`` (what it measured before) stay in the results."""

    def __init__(self, message: str, figures: dict[str, float]) -> None:
        super().__init__(message)
        self.figures = figures
