"""NRNS image-goal episodes: generated per house, and the episode files of whole splits with their fixed subsets."""
