"""The learning core without ROS: PPO, reward learning (GAIL), Algorithm 1, rollouts, checkpoints, gradient averaging."""
