"""Offline replay of adaptive routing signals against fixed scheduling, and the oracle bound (paper App. D)."""
