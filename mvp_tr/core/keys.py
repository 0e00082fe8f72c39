"""Every TensorDict key used across layers, defined once (``docs/design.md``, keys).

The layout is torchrl's TED / VLA layout so that OpenX and LeRobot data map 1:1:

| key                                   | dtype, shape            | meaning                                 |
|---------------------------------------|-------------------------|-----------------------------------------|
| ("observation", "image", <camera>)    | uint8 [..., H, W, 3]    | camera frames; cameras "wrist", "table" |
| ("observation", "state")              | float32 [..., n+1]      | joint positions (rad) + gripper         |
| ("observation", "feature", <camera>)  | float32 [..., D]        | frozen encoder output                   |
| ("observation", "privileged")         | float32 [..., P]        | simulated tasks only: the expert's state |
| "action"                              | float32 [..., n+1]      | delta joint-position target, gripper last |
| ("next", "success"), ("next", "done") | bool [..., 1]           | task success; episode end               |
| "variation"                           | int64 [..., 1]          | evaluation variation id, -1 for random resets |
| "episode"                             | int64 [...]             | episode index inside a dataset          |

Camera frames are channels last, torchrl's pixel layout (``GymEnv(from_pixels=True)``'s ``"pixels"``):
``ToTensorImage(in_keys=[image_key(cam)])`` makes them float ``[..., 3, H, W]`` in [0, 1], which
``Resize`` and :class:`encoders.EncoderTransform` take. The encoders themselves (``Encoder.forward``),
the dataset's frames on disk and the pixel augmentation are channels first, uint8 ``[..., 3, H, W]``;
:class:`~encoders.EncoderTransform` and :class:`~encoders.EncoderModule` convert at that boundary.

The ``"variation"`` id says where an episode started: ``-1`` a random training reset, ``0..15`` test
variation k (the 16 reported ones), ``16..24`` validation variation j = id - 16 (fixed positions
off the test grid, where defaults and hyper-parameters are chosen). :func:`variation_id` and
:func:`split_of` convert; any id >= 0 is an evaluation variation, never training data.
"""

from __future__ import annotations

OBSERVATION = "observation"
NEXT = "next"
CAMERAS = ("wrist", "table")
DEFAULT_CAMERA = "wrist"

STATE = (OBSERVATION, "state")
PRIVILEGED = (OBSERVATION, "privileged")  # float32 [..., P]: what a simulated task's expert reads (oracle_state)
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

NUM_VARIATIONS = 16      # test variations, ids 0..15: only ever reported
NUM_VAL_VARIATIONS = 9   # validation variations, ids 16..24: defaults and hyper-parameters are chosen here
RANDOM_VARIATION = -1
SPLITS = ("test", "val")
_NUM = {"test": NUM_VARIATIONS, "val": NUM_VAL_VARIATIONS}
_FIRST_ID = {"test": 0, "val": NUM_VARIATIONS}


def num_variations(split: str = "test") -> int:
    """How many fixed variations a split has: 16 for ``"test"``, 9 for ``"val"``.

    Example:
        >>> num_variations("val")
        9
    """
    if split not in _NUM:
        raise ValueError(f"split={split!r} is unknown; use one of {SPLITS}")
    return _NUM[split]


def variation_id(k: int, split: str = "test") -> int:
    """The ``"variation"`` id of fixed variation ``k`` of ``split``: k for test, 16 + k for val.

    Example:
        >>> variation_id(3), variation_id(3, "val")
        (3, 19)
    """
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < num_variations(split):
        raise ValueError(f"{split} variation {k!r} is out of range; use an int in [0, {num_variations(split)})")
    return _FIRST_ID[split] + k


def split_of(vid: int) -> tuple[str, int] | None:
    """``(split, k)`` of a ``"variation"`` id, or None for a random reset (-1).

    Example:
        >>> split_of(19), split_of(-1)
        (('val', 3), None)
    """
    vid = int(vid)
    if vid == RANDOM_VARIATION:
        return None
    for split in SPLITS:
        if 0 <= vid - _FIRST_ID[split] < _NUM[split]:
            return split, vid - _FIRST_ID[split]
    raise ValueError(f"variation id {vid} is neither -1 (random reset) nor in "
                     f"[0, {NUM_VARIATIONS + NUM_VAL_VARIATIONS})")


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

# the privileged-state contender of recipes.compare: the controller on the task's privileged state
# (what its expert reads) plus proprio, no pixels; a deployed policy of this name reads no camera
ORACLE = "oracle_state"
