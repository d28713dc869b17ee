"""The simulation room: houses, the pybullet world, geodesics, NRNS episodes, privileged baselines.

Never imports torch or the agent room (import-linter enforces it).
"""
