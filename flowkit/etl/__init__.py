"""flowkit.etl."""
