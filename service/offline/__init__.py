"""Offline tools: the experiments, log evaluation, the demo and the one training
recipe. The daemon never imports them."""
