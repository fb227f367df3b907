//! Evaluation: VLN-CE metrics (and, next, the episode loop, records and reports).

pub mod metrics;
