//! Evaluation: VLN-CE metrics (and, next, the episode loop, records and reports).

pub mod disturb;
pub mod error;
pub mod metrics;
pub mod output;
pub mod pictures;
pub mod record;
pub mod regress;
pub mod report;
pub mod run;
pub mod shard;
pub mod sweep;
pub mod workers;

pub use error::EvalError;
