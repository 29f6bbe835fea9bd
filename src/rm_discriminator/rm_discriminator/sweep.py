"""Moved to ``rm_discriminator.experiments.sweep``; ``python -m rm_discriminator.sweep`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.sweep", "rm_discriminator.experiments.sweep", __name__)
