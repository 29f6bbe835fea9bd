"""Moved to ``rm_discriminator.experiments.evaluate``; ``python -m rm_discriminator.evaluate`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.evaluate", "rm_discriminator.experiments.evaluate", __name__)
