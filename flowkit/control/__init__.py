"""flowkit.control."""
