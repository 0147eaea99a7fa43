"""flowkit.cli."""
