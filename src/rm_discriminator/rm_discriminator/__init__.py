"""Discriminator/learner node: builds rollouts, computes surrogate rewards -log(1-D) and trains with PPO (Relational Mimic, Algorithm 1)."""
