"""Running episodes: the episode loop shared by both paths, in-process evaluation, the privileged baselines, the simulated human."""
