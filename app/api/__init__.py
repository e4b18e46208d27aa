"""The JSON API (/api/...): dependencies in deps.py, one router module per resource in routes/."""
