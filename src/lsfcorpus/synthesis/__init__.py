"""synthesis wing."""
