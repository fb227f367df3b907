//! The simulator contract (SPEC §1): reset to an episode, step a low-level action, render the
//! 12-view RGB-D panorama at the current pose, geodesic distance and the shortest-path next
//! action. Everything is in the habitat frame.

use ndarray::{Array3, Array4};
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::Episode;
use stbooster_scenes::geometry::{heading_to_quat, heading_vector};
use stbooster_scenes::Action;

use stbooster_scenes::NavGrid;

use crate::error::{Result, SimError};

/// Number of views in a panorama; view `i` looks at heading θ + 30°·i (counter-clockwise).
pub const VIEWS: usize = 12;

/// Which backend renders and moves the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// The embedded default: MuJoCo, off-screen on EGL; navigation on the scene's grid in Rust.
    Mujoco,
    /// habitat-sim for Matterport3D / R2R-CE (where the user has it installed).
    Habitat,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Mujoco => "mujoco",
            BackendKind::Habitat => "habitat",
        }
    }
}

fn default_backend() -> BackendKind {
    BackendKind::Mujoco
}

/// Simulator settings (`[sim]` in a config). Units are in the field names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    #[serde(default = "default_backend")]
    pub backend: BackendKind,
    pub rgb_height: usize,
    pub rgb_width: usize,
    pub depth_height: usize,
    pub depth_width: usize,
    pub hfov_deg: f64,
    pub camera_height_m: f64,
    pub agent_radius_m: f64,
    pub agent_height_m: f64,
    pub forward_step_m: f64,
    pub turn_angle_deg: f64,
    pub depth_max_m: f64,
    /// The shortest-path follower stops within this geodesic distance of its goal.
    pub follower_goal_radius_m: f64,
    /// habitat only: the directory that R2R-CE `scene_id`s are relative to.
    #[serde(default)]
    pub habitat_scenes_dir: Option<std::path::PathBuf>,
}

impl Default for SimConfig {
    /// VLN-CE's settings (RGB 224², depth 256², HFOV 90°, camera 1.25 m, 0.25 m / 15°).
    fn default() -> Self {
        SimConfig {
            backend: BackendKind::Mujoco,
            rgb_height: 224,
            rgb_width: 224,
            depth_height: 256,
            depth_width: 256,
            hfov_deg: 90.0,
            camera_height_m: 1.25,
            agent_radius_m: 0.1,
            agent_height_m: 1.5,
            forward_step_m: 0.25,
            turn_angle_deg: 15.0,
            depth_max_m: 10.0,
            follower_goal_radius_m: 0.25,
            habitat_scenes_dir: None,
        }
    }
}

impl SimConfig {
    /// Checks ranges that serde cannot, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, value: String, message: &str| {
            Err(SimError::Config {
                field: format!("sim.{field}"),
                value,
                message: message.into(),
            })
        };
        for (f, v) in [
            ("rgb_height", self.rgb_height),
            ("rgb_width", self.rgb_width),
            ("depth_height", self.depth_height),
            ("depth_width", self.depth_width),
        ] {
            if !(8..=2048).contains(&v) {
                return bad(f, v.to_string(), "must be in 8..=2048 pixels");
            }
        }
        if self.rgb_height != self.rgb_width || self.depth_height != self.depth_width {
            return bad(
                "rgb_height/rgb_width",
                format!("{}x{}", self.rgb_height, self.rgb_width),
                "views are square (HFOV = VFOV)",
            );
        }
        for (f, v) in [
            ("hfov_deg", self.hfov_deg),
            ("camera_height_m", self.camera_height_m),
            ("agent_radius_m", self.agent_radius_m),
            ("agent_height_m", self.agent_height_m),
            ("forward_step_m", self.forward_step_m),
            ("turn_angle_deg", self.turn_angle_deg),
            ("depth_max_m", self.depth_max_m),
            ("follower_goal_radius_m", self.follower_goal_radius_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(f, v.to_string(), "must be a positive number");
            }
        }
        if self.hfov_deg >= 180.0 {
            return bad("hfov_deg", self.hfov_deg.to_string(), "must be below 180");
        }
        Ok(())
    }

    /// The dictionary the Python backend takes (docs/BRIDGE.md, "Backend interface"): the
    /// rendering and motion settings of [`SimConfig::bridge_json`] and the follower's goal
    /// radius (which habitat's follower needs; it changes no pixel).
    pub fn backend_json(&self) -> String {
        let mut v = self.bridge_value();
        if let Some(m) = v.as_object_mut() {
            m.insert(
                "follower_goal_radius_m".into(),
                self.follower_goal_radius_m.into(),
            );
        }
        v.to_string()
    }

    /// What the simulator renders and how it moves: the encoders' feature-cache key
    /// (`train::rollout::encoder_key`), so the follower's radius is not in it.
    pub fn bridge_json(&self) -> String {
        self.bridge_value().to_string()
    }

    fn bridge_value(&self) -> serde_json::Value {
        serde_json::json!({
            "rgb_height": self.rgb_height,
            "rgb_width": self.rgb_width,
            "depth_height": self.depth_height,
            "depth_width": self.depth_width,
            "hfov_deg": self.hfov_deg,
            "camera_height_m": self.camera_height_m,
            "agent_radius_m": self.agent_radius_m,
            "agent_height_m": self.agent_height_m,
            "forward_step_m": self.forward_step_m,
            "turn_angle_deg": self.turn_angle_deg,
            "depth_max_m": self.depth_max_m,
        })
    }
}

/// The agent's pose: position on the floor and heading (habitat frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: [f64; 3],
    /// Radians, counter-clockwise from −z.
    pub heading: f64,
}

impl Pose {
    pub fn rotation(&self) -> [f64; 4] {
        heading_to_quat(self.heading)
    }
    /// Forward unit vector `(x, z)`.
    pub fn forward(&self) -> [f64; 2] {
        let v = heading_vector(self.heading);
        [v.x, v.y]
    }
}

/// What one low-level step did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    pub pose: Pose,
    pub collided: bool,
}

/// A 12-view RGB-D panorama, in memory the Rust side owns; the backend writes into it.
#[derive(Debug, Clone, PartialEq)]
pub struct Panorama {
    /// `[12, H, W, 3]`
    pub rgb: Array4<u8>,
    /// `[12, H', W']`, metres.
    pub depth: Array3<f32>,
}

impl Panorama {
    pub fn new(cfg: &SimConfig) -> Panorama {
        Panorama {
            rgb: Array4::zeros((VIEWS, cfg.rgb_height, cfg.rgb_width, 3)),
            depth: Array3::zeros((VIEWS, cfg.depth_height, cfg.depth_width)),
        }
    }
}

/// A top-down picture of the scene and the map from pixels to the floor.
#[derive(Debug, Clone)]
pub struct TopDown {
    /// `[h, w, 3]` row-major RGB.
    pub rgb: Vec<u8>,
    pub height: usize,
    pub width: usize,
    /// Pixel `(row, col)` centre is at `x = x_min + (col + ½)·mpp`, `z = z_min + (row + ½)·mpp`.
    pub x_min: f64,
    pub z_min: f64,
    pub metres_per_pixel: f64,
}

impl TopDown {
    /// Pixel `(col, row)` of a floor point.
    pub fn to_pixel(&self, x: f64, z: f64) -> (f64, f64) {
        (
            (x - self.x_min) / self.metres_per_pixel - 0.5,
            (z - self.z_min) / self.metres_per_pixel - 0.5,
        )
    }
}

/// A simulator for VLN-CE episodes.
pub trait Simulator {
    /// Loads the episode's scene (when it changes) and places the agent at its start.
    fn reset(&mut self, episode: &Episode) -> Result<Pose>;
    /// Executes one low-level action; STOP does not move.
    fn step(&mut self, action: Action) -> Result<StepOutcome>;
    /// Renders the panorama at the current pose into `out`.
    fn panorama(&mut self, out: &mut Panorama) -> Result<()>;
    /// The current pose.
    fn pose(&self) -> Result<Pose>;
    /// Geodesic distance in metres between two points of the current scene (`INFINITY` when
    /// unreachable).
    fn geodesic_distance(&mut self, a: [f64; 3], b: [f64; 3]) -> Result<f64>;
    /// The shortest-path follower's next action from the current pose toward `goal`.
    fn next_action(&mut self, goal: [f64; 3]) -> Result<Action>;
    /// A top-down picture of the current scene, `width_px` wide.
    fn topdown(&mut self, width_px: usize) -> Result<TopDown>;
    /// The simulator's settings.
    fn config(&self) -> &SimConfig;
}

/// How far outside its scene's navigation grid an episode's position may lie (metres) before
/// the episode is refused at reset ([`SimError::OutsideScene`]).
pub const OUTSIDE_SCENE_MARGIN_M: f64 = 1.0;

/// Every grid-backed simulator's reset check: an episode position off the scene (a goal at
/// x = 1e308) is that episode's error, before anything measures, follows or draws it.
pub fn check_inside_scene(grid: &NavGrid, episode: &Episode) -> Result<()> {
    let Some((field, position)) = grid.outside_episode(episode, OUTSIDE_SCENE_MARGIN_M) else {
        return Ok(());
    };
    let (x0, z0, x1, z1) = grid.extent();
    Err(SimError::OutsideScene {
        episode: episode.episode_id.to_string(),
        scene_id: episode.scene_id.clone(),
        field,
        detail: format!(
            "{position:?} lies outside the scene (its navigation grid spans x {x0:.2} … {x1:.2} m, z {z0:.2} … {z1:.2} m)"
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The backend gets the follower's radius; the feature-cache key (`bridge_json`) stays as
    /// it was, so existing caches keep their key.
    #[test]
    fn the_backend_gets_the_follower_radius_and_the_cache_key_keeps_its_text() {
        let cfg = SimConfig {
            follower_goal_radius_m: 0.4,
            ..SimConfig::default()
        };
        let backend: serde_json::Value = serde_json::from_str(&cfg.backend_json()).expect("json");
        assert_eq!(backend["follower_goal_radius_m"], 0.4);
        assert_eq!(
            cfg.bridge_json(),
            r#"{"agent_height_m":1.5,"agent_radius_m":0.1,"camera_height_m":1.25,"depth_height":256,"depth_max_m":10.0,"depth_width":256,"forward_step_m":0.25,"hfov_deg":90.0,"rgb_height":224,"rgb_width":224,"turn_angle_deg":15.0}"#
        );
        let mut without = backend;
        without
            .as_object_mut()
            .expect("object")
            .remove("follower_goal_radius_m");
        assert_eq!(without.to_string(), cfg.bridge_json());
    }
}
