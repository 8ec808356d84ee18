"""Bundled data files (the demo model)."""
