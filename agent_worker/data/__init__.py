"""Demonstration data: the LAVN layout's reader and synthetic demonstrations for tests."""
