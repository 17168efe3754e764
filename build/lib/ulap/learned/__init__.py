"""Learned base policies: the "VLA" of a chain that, like the paper's base policies, acts from its
current observation only (the two camera views, proprioception and the task) and whose long open-loop
chunks go stale (paper App. F: SmolVLA generating 50 actions, executing more of them costs success).

The architecture is an ACT-style CVAE transformer (ulap/baselines/act/model.py) at a larger width than the
ACT baseline, on the frozen encoder's feature maps, generating `chunk` (>= 48) actions per call, trained
by behaviour cloning on the scripted teachers' demonstrations (`train.py`). `policy.py` serves it through
the Policy interface every base policy implements (in process, behind `ulap serve`, through `ulap proxy`).
"""
