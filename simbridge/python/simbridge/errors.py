"""Errors raised across the bridge (docs/BRIDGE.md, "Errors").

The Rust side turns any Python exception into a typed error carrying the traceback; these classes
let it tell the expected failures apart from bugs.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Base class of every error the bridge raises on purpose."""


class ConfigError(BridgeError, ValueError):
    """The backend config dict has unknown or missing keys, or a bad value."""


class SceneError(BridgeError):
    """A scene file is missing or invalid; the message names the path."""


class InvalidPose(BridgeError, ValueError):
    """The requested pose is in collision, off the navigable space, or not a pure yaw."""


class BackendUnavailable(BridgeError, ImportError):
    """The simulator a backend needs cannot be imported; the message says what to install."""
