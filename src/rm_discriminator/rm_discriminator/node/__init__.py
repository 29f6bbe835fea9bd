"""The learner (discriminator) ROS node and its configuration."""
