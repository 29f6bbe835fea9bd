"""Moved: the architecture table (it includes the reward network) is ``python -m rm_discriminator.experiments.arch_table``."""

raise SystemExit(
    "rm_policy.arch_table moved: run `python -m rm_discriminator.experiments.arch_table [--json]` "
    "(the table includes the reward network, which lives in rm_discriminator)"
)
