"""demo wing."""
