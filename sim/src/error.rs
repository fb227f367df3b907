//! Errors of the simulator bridge.

use std::path::PathBuf;

use stbooster_scenes::SceneError;

/// An error from the simulator or the Python side of the bridge.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A Python exception, with its type, message and formatted traceback.
    #[error("python: {call}: {kind}: {message}\n{traceback}")]
    Python {
        call: String,
        kind: String,
        message: String,
        traceback: String,
    },
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("episode {episode} (scene {scene_id}): start position {position:?} is not navigable: {reason}")]
    InvalidStart {
        episode: String,
        scene_id: String,
        position: [f64; 3],
        reason: String,
    },
    #[error("episode {episode} (scene {scene_id}): field `{field}` = {detail}")]
    OutsideScene {
        episode: String,
        scene_id: String,
        field: String,
        /// The value and the scene's extent.
        detail: String,
    },
    #[error("episode {episode}: field `start_rotation` = {rotation:?}: not a rotation about the vertical axis")]
    InvalidRotation { episode: String, rotation: [f64; 4] },
    #[error("no project virtualenv found (looked for .venv/pyvenv.cfg in: {}); run ./scripts/setup, or set STBOOSTER_VENV", searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    NoVirtualenv { searched: Vec<PathBuf> },
    #[error("the virtualenv {venv} is Python {venv_version}, but this binary embeds Python {linked}: rebuild with PYO3_PYTHON={venv}/bin/python (./scripts/setup does)")]
    PythonMismatch {
        venv: PathBuf,
        venv_version: String,
        linked: String,
    },
    #[error("{what}: expected shape {expected:?}, got {got:?}")]
    Shape {
        what: &'static str,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("no episode loaded: call reset first")]
    NotReset,
    /// The backend could not load a scene file it found (one line: file, line, the engine's
    /// message; the Python traceback goes to the debug log).
    #[error("scene `{scene_id}`: {message}")]
    SceneLoad { scene_id: String, message: String },
    #[error("config: field `{field}` = {value}: {message}")]
    Config {
        field: String,
        value: String,
        message: String,
    },
}

pub type Result<T, E = SimError> = std::result::Result<T, E>;
