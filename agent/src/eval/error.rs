//! Evaluation's errors: the run directory (`episodes.jsonl`, `run.json`, `metrics.json`,
//! `report.md`), the disturbances' levels and the instruction ablation. Each names the file,
//! the field and the value at fault; an episode's own failure is the driver's
//! [`EpisodeError`](crate::episode::EpisodeError), recorded in that episode's record.

use std::path::PathBuf;

use stbooster_scenes::SceneError;

/// An error of an evaluation run (not of one episode: those are recorded, and the run goes on).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Creating, opening, reading or truncating a file of the run directory.
    #[error("{doing} {}: {error}", path.display())]
    Io {
        doing: &'static str,
        path: PathBuf,
        error: std::io::Error,
    },
    /// A line of `episodes.jsonl` that is no episode record (a torn last line is dropped, not
    /// this).
    #[error("{}: line {line} is not an episode record: {error}", path.display())]
    Record {
        path: PathBuf,
        line: usize,
        error: serde_json::Error,
    },
    /// `run.json` is there but is no JSON.
    #[error("{}: unreadable run description: {error}", path.display())]
    RunDescription {
        path: PathBuf,
        error: serde_json::Error,
    },
    /// `run.json` describes another run than this one (`field` is the first that differs).
    #[error("{} holds a run with another `{field}` ({old} vs {new}): use another --out to start a new run, or the same arguments to resume", dir.display())]
    AnotherRun {
        dir: PathBuf,
        field: &'static str,
        old: String,
        new: String,
    },
    /// What could not be written as JSON (`what`: a record, the metrics, the run description).
    #[error("{what}: not serialisable as JSON: {error}")]
    Serialise {
        what: String,
        error: serde_json::Error,
    },
    /// `disturb.KEY = VALUE` outside [0, 1].
    #[error("disturb.{key} = {value}: must be in [0, 1]")]
    DisturbLevel { key: String, value: f64 },
    /// `instruction = "other"` on a split of fewer than two episodes.
    #[error("instruction = \"other\" needs a split of two episodes or more (this one has {episodes}): each episode takes another's instruction")]
    OtherInstruction { episodes: usize },
    /// `sweep.json` is there but holds no sweep rows.
    #[error("{}: not a sweep file: {error}", path.display())]
    SweepFile {
        path: PathBuf,
        error: serde_json::Error,
    },
    /// Writing a file atomically (the scenes crate's `write_atomic` names it).
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// Drawing or writing a picture or a plot.
    #[error(transparent)]
    Picture(#[from] crate::io::PictureError),
}

impl EvalError {
    /// An I/O error `doing` something to `path`.
    pub fn io(doing: &'static str, path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        EvalError::Io {
            doing,
            path: path.into(),
            error,
        }
    }

    /// A JSON serialisation error of `what`.
    pub fn serialise(what: impl Into<String>, error: serde_json::Error) -> Self {
        EvalError::Serialise {
            what: what.into(),
            error,
        }
    }
}
