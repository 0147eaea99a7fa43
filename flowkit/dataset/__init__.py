"""flowkit.dataset."""
