//! Errors of the scenes crate: every message names the file, the field and the value at fault.

use std::path::PathBuf;

/// An error reading or writing scenes, navigation grids or episode files.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: field `{field}`: {message}")]
    Json {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("scene `{scene_id}` not found: expected a scene directory at {path} (generate scenes with `stbooster scenes generate`, or pass --data)")]
    MissingScene { scene_id: String, path: PathBuf },
    #[error("scene `{scene_id}`: {file} is missing from its directory {dir} (deleted? regenerate the scene set with `stbooster scenes generate`)", file = path.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(), dir = path.parent().map(|d| d.display().to_string()).unwrap_or_default())]
    MissingSceneFile { scene_id: String, path: PathBuf },
    #[error("{path}: field `{field}` = {value}: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        value: String,
        message: String,
    },
    #[error("generation: {0}")]
    Generation(String),
}

impl SceneError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SceneError::Io {
            path: path.into(),
            source,
        }
    }
}

pub type Result<T, E = SceneError> = std::result::Result<T, E>;
