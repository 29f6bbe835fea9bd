"""Moved to ``rm_discriminator.experiments.rl``; ``python -m rm_discriminator.rl`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.rl", "rm_discriminator.experiments.rl", __name__)
