//! The simulator contract without Python (SPEC §1): the [`Simulator`] trait the agent drives, its
//! types ([`Pose`], [`Panorama`], [`SimConfig`], [`StepOutcome`], [`TopDown`]) and errors, and the
//! Python-free [`FakeSimulator`] / [`Recorder`] the agent's loop tests run on. The model and the
//! scenes depend on this crate, never on the pyo3 bridge (`stbooster-simbridge`), which
//! implements the trait over the embedded Python backends.

pub mod error;
pub mod replay;
pub mod sim;

pub use error::SimError;
pub use replay::{FakeSimulator, Recorder, Recording};
pub use sim::{BackendKind, Panorama, Pose, SimConfig, Simulator, StepOutcome, TopDown, VIEWS};
