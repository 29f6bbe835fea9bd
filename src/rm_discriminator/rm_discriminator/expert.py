"""Moved to ``rm_discriminator.experts.trainer``; ``python -m rm_discriminator.expert`` still runs it."""

from rm_discriminator._moved import forward

forward("rm_discriminator.expert", "rm_discriminator.experts.trainer", __name__)
