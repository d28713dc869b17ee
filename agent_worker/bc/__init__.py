"""The behaviour-cloning baseline agent (`bc`)."""
