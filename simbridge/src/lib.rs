//! The simulator bridge (SPEC §1): [`BridgeSimulator`], the [`Simulator`] over the Python
//! `simbridge` package embedded through pyo3 (MuJoCo on EGL by default, habitat-sim where
//! installed). The wire contract is `docs/BRIDGE.md`. The trait and its types live in the
//! pyo3-free `stbooster-sim` crate and are re-exported here.

pub mod bridge;
pub mod python;

pub use stbooster_sim::{error, replay, sim};

pub use bridge::BridgeSimulator;
pub use stbooster_sim::{
    BackendKind, FakeSimulator, Panorama, Pose, Recorder, Recording, SimConfig, SimError,
    Simulator, StepOutcome, TopDown, VIEWS,
};
