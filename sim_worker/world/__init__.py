"""The world an agent moves in: navigation grid, motion and collisions, geodesics, the shortest-path follower, the camera and renderer, a house as an environment."""
