"""Labelled views for the learned goal matcher: around episode-like goals, and mined from an agent's own runs."""
