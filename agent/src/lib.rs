//! ST-Booster for VLN-CE: the agent process. This crate holds the typed configuration, the
//! command-line front end's building blocks and, as the model lands, the step loop; the
//! simulator lives behind `stbooster_simbridge::Simulator` and the houses in `stbooster_scenes`.

pub mod config;
pub mod control;
pub mod episode;
pub mod eval;
pub mod io;
mod layers;
pub mod model;
pub mod train;
