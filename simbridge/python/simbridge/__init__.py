"""simbridge: the Python half of the stbooster simulator bridge (docs/BRIDGE.md).

``make_backend("mujoco" | "habitat", config)`` returns a :class:`Backend`; everything crossing it
is in the habitat frame (y up, heading 0 looks along -z, quaternions ``[x, y, z, w]``).
"""

import os

# mujoco reads MUJOCO_GL at its first import: set the headless default before anyone imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

from . import errors, frames  # noqa: E402
from .backend import (  # noqa: E402
    ACTIONS,
    FORWARD,
    NUM_VIEWS,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    VIEW_STEP_DEG,
    Backend,
    BackendConfig,
    make_backend,
)
from .errors import (  # noqa: E402
    BackendUnavailable,
    BridgeError,
    ConfigError,
    InvalidPose,
    SceneError,
)

__version__ = "0.1.0"

__all__ = [
    "ACTIONS",
    "FORWARD",
    "NUM_VIEWS",
    "STOP",
    "TURN_LEFT",
    "TURN_RIGHT",
    "VIEW_STEP_DEG",
    "Backend",
    "BackendConfig",
    "BackendUnavailable",
    "BridgeError",
    "ConfigError",
    "InvalidPose",
    "SceneError",
    "errors",
    "frames",
    "make_backend",
]
