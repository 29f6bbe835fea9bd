"""Experiments on trained runs: evaluation, sweeps, reports, CCDFs, plain RL from pixels."""
