"""What the agent computes from images without learning at run time: keypoint matching, the memory proxy map, the isomap imitator, the Det rule."""
