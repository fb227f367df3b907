//! A [`Simulator`] without Python, for the agent's unit tests: [`FakeSimulator`] moves the agent
//! on a scene's navigation grid (the grid the MuJoCo bridge computes geodesics and the follower
//! on) and replays panoramas — and, where recorded, step outcomes — that a [`Recorder`] captured
//! from a real simulator. A replayed episode therefore sees exactly what the recorded one saw,
//! pixel for pixel and pose for pose, and a loop can be tested without rendering. It is a test
//! double for the loops above the simulator, never for the bridge itself, whose own tests run
//! the real MuJoCo backend.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use stbooster_scenes::episodes::Episode;
use stbooster_scenes::generate::scene_dir;
use stbooster_scenes::geometry::{quat_to_heading, wrap_angle, P2};
use stbooster_scenes::{Action, NavGrid};

use crate::error::{Result, SimError};
use crate::sim::{check_inside_scene, Panorama, Pose, SimConfig, Simulator, StepOutcome, TopDown};

/// A pose rounded to 1 mm and 10⁻⁴ rad, as a key of recorded observations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PoseKey(i64, i64, i64);

impl From<&Pose> for PoseKey {
    fn from(p: &Pose) -> Self {
        PoseKey(
            (p.position[0] * 1000.0).round() as i64,
            (p.position[2] * 1000.0).round() as i64,
            (p.heading * 1e4).round() as i64,
        )
    }
}

/// What a [`Recorder`] saw: panoramas by pose, step outcomes by pose and action, per scene.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    panoramas: HashMap<(String, PoseKey), Panorama>,
    steps: HashMap<(String, PoseKey, u8), StepOutcome>,
}

impl Recording {
    /// Panoramas recorded.
    pub fn panoramas(&self) -> usize {
        self.panoramas.len()
    }
    /// Step outcomes recorded.
    pub fn steps(&self) -> usize {
        self.steps.len()
    }
}

/// Passes every call through to `inner` and records its panoramas and step outcomes.
#[derive(Debug)]
pub struct Recorder<S: Simulator> {
    pub inner: S,
    pub recording: Recording,
    scene: Option<String>,
}

impl<S: Simulator> Recorder<S> {
    pub fn new(inner: S) -> Self {
        Recorder {
            inner,
            recording: Recording::default(),
            scene: None,
        }
    }
}

impl<S: Simulator> Simulator for Recorder<S> {
    fn reset(&mut self, episode: &Episode) -> Result<Pose> {
        self.scene = Some(episode.scene_id.clone());
        self.inner.reset(episode)
    }
    fn step(&mut self, action: Action) -> Result<StepOutcome> {
        let before = PoseKey::from(&self.inner.pose()?);
        let s = self.inner.step(action)?;
        let scene = self.scene.clone().ok_or(SimError::NotReset)?;
        self.recording
            .steps
            .insert((scene, before, action.code()), s);
        Ok(s)
    }
    fn panorama(&mut self, out: &mut Panorama) -> Result<()> {
        self.inner.panorama(out)?;
        let key = PoseKey::from(&self.inner.pose()?);
        let scene = self.scene.clone().ok_or(SimError::NotReset)?;
        self.recording.panoramas.insert((scene, key), out.clone());
        Ok(())
    }
    fn pose(&self) -> Result<Pose> {
        self.inner.pose()
    }
    fn geodesic_distance(&mut self, a: [f64; 3], b: [f64; 3]) -> Result<f64> {
        self.inner.geodesic_distance(a, b)
    }
    fn next_action(&mut self, goal: [f64; 3]) -> Result<Action> {
        self.inner.next_action(goal)
    }
    fn topdown(&mut self, width_px: usize) -> Result<TopDown> {
        self.inner.topdown(width_px)
    }
    fn config(&self) -> &SimConfig {
        self.inner.config()
    }
}

/// The grid-and-replay simulator (see the module's documentation).
#[derive(Debug)]
pub struct FakeSimulator {
    cfg: SimConfig,
    data: PathBuf,
    recording: Recording,
    scene: Option<String>,
    grid: Option<NavGrid>,
    pose: Option<Pose>,
}

impl FakeSimulator {
    /// A simulator over `data/scenes/*/nav.png`, replaying `recording` (empty: every panorama
    /// request is an error, motion is the grid's).
    pub fn new(cfg: &SimConfig, data: &Path, recording: Recording) -> Result<FakeSimulator> {
        cfg.validate()?;
        Ok(FakeSimulator {
            cfg: cfg.clone(),
            data: data.to_path_buf(),
            recording,
            scene: None,
            grid: None,
            pose: None,
        })
    }

    fn grid(&mut self) -> Result<&mut NavGrid> {
        self.grid.as_mut().ok_or(SimError::NotReset)
    }
}

impl Simulator for FakeSimulator {
    fn reset(&mut self, episode: &Episode) -> Result<Pose> {
        let id = episode.episode_id.to_string();
        self.pose = None;
        if self.scene.as_deref() != Some(episode.scene_id.as_str()) {
            self.grid = Some(NavGrid::load(&scene_dir(&self.data, &episode.scene_id))?);
            self.scene = Some(episode.scene_id.clone());
        }
        check_inside_scene(self.grid()?, episode)?;
        let heading = quat_to_heading(episode.start_rotation).ok_or(SimError::InvalidRotation {
            episode: id.clone(),
            rotation: episode.start_rotation,
        })?;
        let p = episode.start_position;
        if !self.grid()?.is_navigable(P2::new(p[0], p[2])) {
            return Err(SimError::InvalidStart {
                episode: id,
                scene_id: episode.scene_id.clone(),
                position: p,
                reason: "inside an obstacle or outside the house (the navigation grid's cell is blocked)".into(),
            });
        }
        let pose = Pose {
            position: p,
            heading,
        };
        self.pose = Some(pose);
        Ok(pose)
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome> {
        let before = self.pose.ok_or(SimError::NotReset)?;
        let scene = self.scene.clone().ok_or(SimError::NotReset)?;
        let key = (scene, PoseKey::from(&before), action.code());
        let out = match self.recording.steps.get(&key) {
            Some(s) => *s,
            None => {
                let turn = self.cfg.turn_angle_deg.to_radians();
                let step_m = self.cfg.forward_step_m;
                match action {
                    Action::Stop => StepOutcome {
                        pose: before,
                        collided: false,
                    },
                    Action::TurnLeft | Action::TurnRight => {
                        let sign = if action == Action::TurnLeft {
                            1.0
                        } else {
                            -1.0
                        };
                        StepOutcome {
                            pose: Pose {
                                position: before.position,
                                heading: wrap_angle(before.heading + sign * turn),
                            },
                            collided: false,
                        }
                    }
                    Action::Forward => {
                        let p = P2::new(before.position[0], before.position[2]);
                        let (q, collided) =
                            self.grid()?.kinematic_forward(p, before.heading, step_m);
                        StepOutcome {
                            pose: Pose {
                                position: [q.x, before.position[1], q.y],
                                heading: before.heading,
                            },
                            collided,
                        }
                    }
                }
            }
        };
        self.pose = Some(out.pose);
        Ok(out)
    }

    fn panorama(&mut self, out: &mut Panorama) -> Result<()> {
        let pose = self.pose.ok_or(SimError::NotReset)?;
        let scene = self.scene.clone().ok_or(SimError::NotReset)?;
        let p = self
            .recording
            .panoramas
            .get(&(scene.clone(), PoseKey::from(&pose)))
            .ok_or_else(|| SimError::Config {
                field: "recording".into(),
                value: format!("scene {scene}, pose {:?} / {}", pose.position, pose.heading),
                message: "no panorama was recorded at this pose".into(),
            })?;
        if p.rgb.shape() != out.rgb.shape() || p.depth.shape() != out.depth.shape() {
            return Err(SimError::Shape {
                what: "replayed panorama",
                expected: out.rgb.shape().to_vec(),
                got: p.rgb.shape().to_vec(),
            });
        }
        out.rgb.assign(&p.rgb);
        out.depth.assign(&p.depth);
        Ok(())
    }

    fn pose(&self) -> Result<Pose> {
        self.pose.ok_or(SimError::NotReset)
    }

    fn geodesic_distance(&mut self, a: [f64; 3], b: [f64; 3]) -> Result<f64> {
        Ok(self
            .grid()?
            .geodesic_distance(P2::new(a[0], a[2]), P2::new(b[0], b[2])))
    }

    fn next_action(&mut self, goal: [f64; 3]) -> Result<Action> {
        let pose = self.pose.ok_or(SimError::NotReset)?;
        let (turn, radius) = (
            self.cfg.turn_angle_deg.to_radians(),
            self.cfg.follower_goal_radius_m,
        );
        Ok(self.grid()?.next_action(
            P2::new(pose.position[0], pose.position[2]),
            pose.heading,
            P2::new(goal[0], goal[2]),
            turn,
            radius,
        ))
    }

    fn topdown(&mut self, width_px: usize) -> Result<TopDown> {
        // the navigation grid drawn from above: free cells white, the rest black
        let g = self.grid()?;
        let m = &g.meta;
        let width = width_px.max(1);
        let mpp = m.width as f64 * m.cell_size_m / width as f64;
        let height = ((m.height as f64 * m.cell_size_m / mpp).ceil() as usize).max(1);
        let origin = P2::new(m.origin[0], m.origin[2]);
        let mut rgb = vec![0u8; width * height * 3];
        for r in 0..height {
            for c in 0..width {
                let p = P2::new(
                    origin.x + (c as f64 + 0.5) * mpp,
                    origin.y + (r as f64 + 0.5) * mpp,
                );
                if g.is_navigable(p) {
                    rgb[(r * width + c) * 3..(r * width + c + 1) * 3].fill(255);
                }
            }
        }
        Ok(TopDown {
            rgb,
            height,
            width,
            x_min: origin.x,
            z_min: origin.y,
            metres_per_pixel: mpp,
        })
    }

    fn config(&self) -> &SimConfig {
        &self.cfg
    }
}
