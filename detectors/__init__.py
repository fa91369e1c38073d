"""Switching decisions: when to trust the learned predictor, when to fall back."""
