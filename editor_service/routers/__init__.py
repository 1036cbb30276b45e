"""Routes by resource: ``edits`` (POST /edit, GET /edits/...) and ``health`` (probes, metrics)."""
