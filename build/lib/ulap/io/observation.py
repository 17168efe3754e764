"""Observation keys shared by simulators, policies and the wire (LIBERO/openpi convention for the
first four; ulap/remote/wire.py maps them to openpi's names). Observations are plain dicts."""

IMAGE = "agentview_image"          # uint8 [h, w, 3], upright
WRIST_IMAGE = "eye_in_hand_image"  # uint8 [h, w, 3], upright
STATE = "state"                    # float32 [Dp]: proprioception (robosuite: eef pos 3 + axis-angle 3 + gripper qpos 2)
PROMPT = "prompt"                  # one-line language instruction
TASK = "task"                      # task id (str)
PRIVILEGED = "privileged"          # dict[str, np.ndarray]: simulator state for scripted teachers only

VIEWS = (IMAGE, WRIST_IMAGE)       # view order of the predictor's inputs: primary, wrist
