"""Policy node: stacks k frames per environment and serves the (Non-)Local agent of Relational Mimic."""
