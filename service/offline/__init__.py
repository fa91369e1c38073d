"""Offline tools: the experiments, log evaluation, the demo and the one training recipe (never imported by the daemon)."""
