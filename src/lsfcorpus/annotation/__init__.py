"""annotation wing."""
