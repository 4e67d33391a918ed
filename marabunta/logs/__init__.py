"""Run logs: the JSON-Lines format, its writer (robot side) and reader (lab side)."""
