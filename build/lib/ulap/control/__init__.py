"""Closed-loop control: schedulers, controllers, the one episode loop, the risk score (paper §3, App. D)."""
