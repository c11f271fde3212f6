"""One-off studies behind docs/ figures: each runs as ``python -m studies.NAME`` and says what it measured."""
