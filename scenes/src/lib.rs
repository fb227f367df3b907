//! Procedural indoor houses for VLN-CE (SPEC §2): layouts with typed rooms, doorways and
//! furniture (`layout`, `catalogue`), their MJCF (`mjcf`), the navigation grid with geodesic
//! distance and the shortest-path follower (`navgrid`), the viewpoint graph (`viewpoints`),
//! instructions (`instructions`), R2R-CE episode files (`episodes`) and the data-set generator
//! (`generate`).

pub mod atomic;
pub mod catalogue;
pub mod episodes;
pub mod error;
pub mod generate;
pub mod geometry;
pub mod instructions;
pub mod layout;
pub mod mjcf;
pub mod navgrid;
pub mod viewpoints;

pub use error::SceneError;
pub use geometry::P2;
pub use navgrid::{Action, NavGrid};
