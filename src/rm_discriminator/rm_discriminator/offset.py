"""Moved to ``rm_discriminator.experts.offset``; ``python -m rm_discriminator.offset`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.offset", "rm_discriminator.experts.offset", __name__)
