"""Moved to ``rm_discriminator.experiments.report``; ``python -m rm_discriminator.report`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.report", "rm_discriminator.experiments.report", __name__)
