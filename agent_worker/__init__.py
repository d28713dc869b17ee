"""The agent room: FeudalNav (memory proxy map, WayNet, goal matching, low-level worker), training, worker loop.

Never imports pybullet or the sim room (import-linter enforces it).
"""
