"""Looking at runs in Rerun."""
