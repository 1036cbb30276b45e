"""Routes by resource: ``edits`` (POST /edit, GET /edits/...), ``health`` (probes, metrics) and
``ui`` (the /ui page of recent edits)."""
