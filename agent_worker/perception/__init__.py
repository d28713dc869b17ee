"""What the agent computes beside its networks: keypoint matching and its calibration, the memory proxy map, the isomap embedding and its imitator."""
