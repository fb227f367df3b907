//! [`BridgeSimulator`]: the [`Simulator`] over a Python `simbridge` backend, embedded with pyo3.
//! Rendering and motion happen in Python (MuJoCo on EGL, or habitat-sim); with MuJoCo, geodesic
//! distance and the shortest-path follower run in Rust on the scene's navigation grid, so they
//! cost no Python round trip. Panorama pixels are written by the backend straight into the
//! caller's [`Panorama`] buffers (numpy arrays borrowed from Rust memory, no copy).

use std::path::{Path, PathBuf};

use numpy::{PyArray3, PyArray4, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use stbooster_scenes::episodes::Episode;
use stbooster_scenes::generate::scene_dir;
use stbooster_scenes::geometry::{quat_to_heading, P2};
use stbooster_scenes::{Action, NavGrid, SceneError};

use crate::error::{Result, SimError};
use crate::python::{init, py_err};
use crate::sim::{
    check_inside_scene, BackendKind, Panorama, Pose, SimConfig, Simulator, StepOutcome, TopDown,
    VIEWS,
};

/// A simulator whose backend lives in the embedded Python.
pub struct BridgeSimulator {
    cfg: SimConfig,
    data_dir: PathBuf,
    backend: Py<PyAny>,
    scene_id: Option<String>,
    grid: Option<NavGrid>,
    pose: Option<Pose>,
}

impl std::fmt::Debug for BridgeSimulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BridgeSimulator")
            .field("backend", &self.cfg.backend)
            .field("scene_id", &self.scene_id)
            .field("pose", &self.pose)
            .finish()
    }
}

/// Closes the backend on the thread that owns the simulator. Dropping the `Py` handle alone would
/// leave the close to Python's finaliser, which pyo3 defers to whichever thread attaches next:
/// another simulator's thread (see `MujocoBackend._current`).
impl Drop for BridgeSimulator {
    fn drop(&mut self) {
        Python::attach(|py| {
            if let Err(e) = self.backend.bind(py).call_method0("close") {
                tracing::warn!("closing the simulator backend: {}", py_err(py, "close", e));
            }
        });
    }
}

impl BridgeSimulator {
    /// Starts Python (once per process) and creates the backend; `data_dir` holds `scenes/`.
    pub fn new(cfg: &SimConfig, data_dir: &Path) -> Result<BridgeSimulator> {
        cfg.validate()?;
        init()?;
        let backend = Python::attach(|py| -> Result<Py<PyAny>> {
            let call = "simbridge.make_backend";
            let m = py
                .import("simbridge")
                .map_err(|e| py_err(py, "import simbridge", e))?;
            let json = py.import("json").map_err(|e| py_err(py, call, e))?;
            let dict = json
                .call_method1("loads", (cfg.backend_json(),))
                .map_err(|e| py_err(py, call, e))?;
            let b = m
                .call_method1("make_backend", (cfg.backend.name(), dict))
                .map_err(|e| py_err(py, call, e))?;
            Ok(b.unbind())
        })?;
        Ok(BridgeSimulator {
            cfg: cfg.clone(),
            data_dir: data_dir.to_path_buf(),
            backend,
            scene_id: None,
            grid: None,
            pose: None,
        })
    }

    /// The navigation grid of the current scene (MuJoCo backend).
    pub fn nav_grid(&mut self) -> Option<&mut NavGrid> {
        self.grid.as_mut()
    }

    pub fn scene_id(&self) -> Option<&str> {
        self.scene_id.as_deref()
    }

    fn call<'py, A>(&self, py: Python<'py>, method: &str, args: A) -> Result<Bound<'py, PyAny>>
    where
        A: pyo3::call::PyCallArgs<'py>,
    {
        self.backend
            .bind(py)
            .call_method1(method, args)
            .map_err(|e| py_err(py, &format!("backend.{method}"), e))
    }

    fn scene_path(&self, scene_id: &str) -> Result<PathBuf> {
        match self.cfg.backend {
            BackendKind::Mujoco => {
                let dir = scene_dir(&self.data_dir, scene_id);
                if !dir.is_dir() {
                    return Err(SceneError::MissingScene {
                        scene_id: scene_id.to_string(),
                        path: dir,
                    }
                    .into());
                }
                let xml = dir.join("house.xml");
                if !xml.is_file() {
                    return Err(SceneError::MissingSceneFile {
                        scene_id: scene_id.to_string(),
                        path: xml,
                    }
                    .into());
                }
                Ok(dir)
            }
            BackendKind::Habitat => {
                let base = self
                    .cfg
                    .habitat_scenes_dir
                    .clone()
                    .unwrap_or_else(|| self.data_dir.join("scene_datasets"));
                let p = base.join(scene_id);
                if !p.is_file() {
                    return Err(SceneError::MissingScene {
                        scene_id: scene_id.to_string(),
                        path: p,
                    }
                    .into());
                }
                Ok(p)
            }
        }
    }

    /// Loads a scene by id (no-op when it is already loaded).
    pub fn load_scene(&mut self, scene_id: &str) -> Result<()> {
        if self.scene_id.as_deref() == Some(scene_id) {
            return Ok(());
        }
        let path = self.scene_path(scene_id)?;
        self.scene_id = None;
        self.grid = match self.cfg.backend {
            BackendKind::Mujoco => Some(NavGrid::load(&path)?),
            BackendKind::Habitat => None,
        };
        Python::attach(|py| {
            self.call(py, "load_scene", (path.to_string_lossy().to_string(),))
                .map(|_| ())
        })
        .map_err(|e| match e {
            // the backend's own verdict on a file it found: one line for the episode's record,
            // the traceback for the debug log
            SimError::Python {
                kind,
                message,
                traceback,
                ..
            } if kind == "SceneError" => {
                tracing::debug!(scene = scene_id, %traceback, "the backend could not load the scene");
                SimError::SceneLoad {
                    scene_id: scene_id.to_string(),
                    message: message.lines().next().unwrap_or_default().to_string(),
                }
            }
            other => other,
        })?;
        self.scene_id = Some(scene_id.to_string());
        Ok(())
    }

    /// Places the agent; `episode` names the episode in errors.
    pub fn set_pose(&mut self, pose: Pose, episode: &str) -> Result<Pose> {
        let scene_id = self.scene_id.clone().ok_or(SimError::NotReset)?;
        if let Some(g) = &self.grid {
            let p = P2::new(pose.position[0], pose.position[2]);
            if !g.is_navigable(p) {
                return Err(SimError::InvalidStart {
                    episode: episode.to_string(),
                    scene_id,
                    position: pose.position,
                    reason: "inside an obstacle or outside the house (the navigation grid's cell is blocked)".into(),
                });
            }
        }
        let res = Python::attach(|py| -> Result<()> {
            match self.backend.bind(py).call_method1(
                "set_pose",
                (pose.position.to_vec(), pose.rotation().to_vec()),
            ) {
                Ok(_) => Ok(()),
                Err(e) => {
                    let err = py_err(py, "backend.set_pose", e);
                    match err {
                        SimError::Python {
                            ref kind,
                            ref message,
                            ..
                        } if kind == "InvalidPose" => Err(SimError::InvalidStart {
                            episode: episode.to_string(),
                            scene_id: scene_id.clone(),
                            position: pose.position,
                            reason: message.clone(),
                        }),
                        other => Err(other),
                    }
                }
            }
        });
        res?;
        let p = self.read_pose()?;
        self.pose = Some(p);
        Ok(p)
    }

    /// Asks the backend for the pose (one Python round trip; [`Simulator::pose`] is cached).
    pub fn read_pose(&self) -> Result<Pose> {
        Python::attach(|py| {
            let r = self.call(py, "get_pose", ())?;
            let (position, rotation): (Vec<f64>, Vec<f64>) = r
                .extract()
                .map_err(|e: PyErr| py_err(py, "backend.get_pose -> (position, rotation)", e))?;
            let bad = || SimError::Python {
                call: "backend.get_pose".into(),
                kind: "ValueError".into(),
                message: format!(
                    "expected ([x, y, z], [x, y, z, w]), got ({position:?}, {rotation:?})"
                ),
                traceback: String::new(),
            };
            let pos: [f64; 3] = position.clone().try_into().map_err(|_| bad())?;
            let rot: [f64; 4] = rotation.clone().try_into().map_err(|_| bad())?;
            let heading = quat_to_heading(rot).ok_or_else(bad)?;
            Ok(Pose {
                position: pos,
                heading,
            })
        })
    }
}

impl Simulator for BridgeSimulator {
    fn reset(&mut self, episode: &Episode) -> Result<Pose> {
        let id = episode.episode_id.to_string();
        self.pose = None;
        self.load_scene(&episode.scene_id)?;
        if let Some(g) = &self.grid {
            check_inside_scene(g, episode)?;
        }
        let heading = quat_to_heading(episode.start_rotation).ok_or(SimError::InvalidRotation {
            episode: id.clone(),
            rotation: episode.start_rotation,
        })?;
        self.set_pose(
            Pose {
                position: episode.start_position,
                heading,
            },
            &id,
        )
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome> {
        let before = self.pose.ok_or(SimError::NotReset)?;
        if action == Action::Stop {
            return Ok(StepOutcome {
                pose: before,
                collided: false,
            });
        }
        let collided = Python::attach(|py| {
            self.call(py, "step", (action.code(),))?
                .extract::<bool>()
                .map_err(|e| py_err(py, "backend.step -> bool", e))
        })?;
        let pose = self.read_pose()?;
        self.pose = Some(pose);
        Ok(StepOutcome { pose, collided })
    }

    fn panorama(&mut self, out: &mut Panorama) -> Result<()> {
        self.pose.ok_or(SimError::NotReset)?;
        let want_rgb = [VIEWS, self.cfg.rgb_height, self.cfg.rgb_width, 3];
        let want_depth = [VIEWS, self.cfg.depth_height, self.cfg.depth_width];
        if out.rgb.shape() != want_rgb {
            return Err(SimError::Shape {
                what: "panorama rgb buffer",
                expected: want_rgb.to_vec(),
                got: out.rgb.shape().to_vec(),
            });
        }
        if out.depth.shape() != want_depth {
            return Err(SimError::Shape {
                what: "panorama depth buffer",
                expected: want_depth.to_vec(),
                got: out.depth.shape().to_vec(),
            });
        }
        Python::attach(|py| -> Result<()> {
            let owner = PyTuple::empty(py).into_any();
            // SAFETY: the arrays view memory owned by `out`, which outlives this call and is not
            // reallocated during it; the backend only writes into them and keeps no reference
            // (docs/BRIDGE.md), and both views are dropped before this closure returns.
            let rgb = unsafe { PyArray4::<u8>::borrow_from_array(&out.rgb, owner.clone()) };
            let depth = unsafe { PyArray3::<f32>::borrow_from_array(&out.depth, owner) };
            self.call(py, "render_panorama", (rgb.clone(), depth.clone()))?;
            drop((rgb, depth));
            Ok(())
        })
    }

    fn pose(&self) -> Result<Pose> {
        self.pose.ok_or(SimError::NotReset)
    }

    fn geodesic_distance(&mut self, a: [f64; 3], b: [f64; 3]) -> Result<f64> {
        if let Some(g) = self.grid.as_mut() {
            return Ok(g.geodesic_distance(P2::new(a[0], a[2]), P2::new(b[0], b[2])));
        }
        self.scene_id.as_ref().ok_or(SimError::NotReset)?;
        Python::attach(|py| {
            self.call(py, "geodesic_distance", (a.to_vec(), b.to_vec()))?
                .extract::<f64>()
                .map_err(|e| py_err(py, "backend.geodesic_distance -> float", e))
        })
    }

    fn next_action(&mut self, goal: [f64; 3]) -> Result<Action> {
        let pose = self.pose.ok_or(SimError::NotReset)?;
        if let Some(g) = self.grid.as_mut() {
            return Ok(g.next_action(
                P2::new(pose.position[0], pose.position[2]),
                pose.heading,
                P2::new(goal[0], goal[2]),
                self.cfg.turn_angle_deg.to_radians(),
                self.cfg.follower_goal_radius_m,
            ));
        }
        Python::attach(|py| {
            let code = self
                .call(py, "next_action", (goal.to_vec(),))?
                .extract::<i64>()
                .map_err(|e| py_err(py, "backend.next_action -> int", e))?;
            Action::from_code(code).ok_or_else(|| SimError::Python {
                call: "backend.next_action".into(),
                kind: "ValueError".into(),
                message: format!("action code {code} is not one of 0..=3"),
                traceback: String::new(),
            })
        })
    }

    fn topdown(&mut self, width_px: usize) -> Result<TopDown> {
        self.scene_id.as_ref().ok_or(SimError::NotReset)?;
        Python::attach(|py| {
            let r = self.call(py, "render_topdown", (width_px,))?;
            let conv = |e: PyErr| py_err(py, "backend.render_topdown -> (rgb, meta)", e);
            let tuple = r.cast::<PyTuple>().map_err(|e| conv(e.into()))?;
            let img = tuple.get_item(0).map_err(conv)?;
            let img = img.cast::<PyArray3<u8>>().map_err(|e| conv(e.into()))?;
            let ro = img.readonly();
            let view = ro.as_array();
            let (h, w, c) = view.dim();
            if c != 3 {
                return Err(SimError::Shape {
                    what: "top-down image",
                    expected: vec![h, w, 3],
                    got: vec![h, w, c],
                });
            }
            let rgb: Vec<u8> = view.iter().copied().collect();
            let meta = tuple.get_item(1).map_err(conv)?;
            let get = |k: &str| -> Result<f64> {
                meta.get_item(k)
                    .and_then(|v| v.extract::<f64>())
                    .map_err(conv)
            };
            Ok(TopDown {
                rgb,
                height: h,
                width: w,
                x_min: get("x_min")?,
                z_min: get("z_min")?,
                metres_per_pixel: get("metres_per_pixel")?,
            })
        })
    }

    fn config(&self) -> &SimConfig {
        &self.cfg
    }
}
