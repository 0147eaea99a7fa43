"""flowkit.viz."""
