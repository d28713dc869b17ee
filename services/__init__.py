"""What every feudalnav process shares: settings, message types, metrics, the CLI entry point.

This room never imports torch, pybullet or another room (import-linter enforces it).
"""
