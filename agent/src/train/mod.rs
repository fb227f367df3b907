//! Training building blocks (issue "Training"): the optimiser with checkpointable state,
//! gradient clipping, schedules, and MLM masking. The training commands build on these.

pub mod mlm;
pub mod optim;
