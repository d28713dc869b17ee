"""Simulated point-click demonstrations in the train houses, written in the LAVN layout."""
