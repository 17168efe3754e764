"""Deployment: VLA-ULAP between a robot and its VLA server (paper §4.4: the local fast path on the robot, the VLA remote)."""
