"""Every TensorDict key used across layers, defined once (DESIGN.md, "Keys").

The layout is torchrl's TED / VLA layout so that OpenX and LeRobot data map 1:1:

| key                                   | dtype, shape            | meaning                                 |
|---------------------------------------|-------------------------|-----------------------------------------|
| ("observation", "image", <camera>)    | uint8 [..., 3, H, W]    | camera frames; cameras "wrist", "table" |
| ("observation", "state")              | float32 [..., n+1]      | joint positions (rad) + gripper         |
| ("observation", "feature", <camera>)  | float32 [..., D]        | frozen encoder output                   |
| "action"                              | float32 [..., n+1]      | delta joint-position target, gripper last |
| ("next", "success"), ("next", "done") | bool [..., 1]           | task success; episode end               |
| "variation"                           | int64 [..., 1]          | evaluation variation, -1 for random resets |
| "episode"                             | int64 [...]             | episode index inside a dataset          |
"""

from __future__ import annotations

OBSERVATION = "observation"
NEXT = "next"
CAMERAS = ("wrist", "table")
DEFAULT_CAMERA = "wrist"

STATE = (OBSERVATION, "state")
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"
NEXT_SUCCESS = (NEXT, SUCCESS)
NEXT_DONE = (NEXT, DONE)
VARIATION = "variation"
EPISODE = "episode"
STEP = "step"

NUM_VARIATIONS = 16
RANDOM_VARIATION = -1


def image_key(camera: str = DEFAULT_CAMERA) -> tuple[str, str, str]:
    """Key of a camera frame: ``("observation", "image", camera)``."""
    return (OBSERVATION, "image", camera)


def feature_key(camera: str = DEFAULT_CAMERA) -> tuple[str, str, str]:
    """Key of a frozen-encoder feature: ``("observation", "feature", camera)``."""
    return (OBSERVATION, "feature", camera)


def next_key(key) -> tuple:
    """The ``("next", ...)`` counterpart of a key."""
    return (NEXT, *key) if isinstance(key, tuple) else (NEXT, key)

# Written by the tasks' action safety layer: True once an action was rejected in this episode.
SAFETY_VIOLATION = "safety_violation"
NEXT_SAFETY_VIOLATION = (NEXT, SAFETY_VIOLATION)
