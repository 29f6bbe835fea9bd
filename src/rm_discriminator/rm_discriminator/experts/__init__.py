"""Proprioceptive experts: the trainer, the offset probe expert, the shipped expert files, demos recorded with them."""
