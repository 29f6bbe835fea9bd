"""MuJoCo simulator node: steps Hopper/Walker2d/InvertedPendulum/Reacher on action topics and publishes rendered 84x84 frames."""
