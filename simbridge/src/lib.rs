//! The simulator bridge (SPEC §1): the [`Simulator`] trait the agent drives, and
//! [`BridgeSimulator`], its implementation over the Python `simbridge` package embedded through
//! pyo3 (MuJoCo on EGL by default, habitat-sim where installed). The wire contract is
//! `docs/BRIDGE.md`.

pub mod bridge;
pub mod error;
pub mod python;
pub mod replay;
pub mod sim;

pub use bridge::BridgeSimulator;
pub use error::SimError;
pub use replay::{FakeSimulator, Recorder, Recording};
pub use sim::{BackendKind, Panorama, Pose, SimConfig, Simulator, StepOutcome, TopDown, VIEWS};
