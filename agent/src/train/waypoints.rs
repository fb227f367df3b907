//! `stbooster train-waypoints` (SPEC §3, CWP): the waypoint predictor and the depth encoder
//! trained on the train houses' viewpoint graphs. A sample is a panorama rendered at a viewpoint
//! (half the time moved up to 0.5 m, since the agent stands wherever its last walk ended) with a
//! random heading; its target is the viewpoint's graph neighbours placed in the polar grid
//! ([`waypoint_targets`]), the loss MSE on the logits. One iteration is `batch` panoramas of one
//! house. The report is the fraction of ground-truth neighbours matched by a candidate within
//! `match_radius_m`, on val_unseen viewpoints.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::read_json;
use stbooster_scenes::generate::scene_dir;
use stbooster_scenes::viewpoints::ViewpointGraph;
use stbooster_simbridge::{BridgeSimulator, Panorama, Pose, Simulator};

use super::config::TrainConfig;
use super::optim::LrSchedule;
use super::state::{poison_for_test, select_vars, Result, RunSpec, Session, TrainError, Trainer};
use crate::model::agent::Agent;
use crate::model::frame::{ego_to_world, world_to_ego};
use crate::model::waypoint::{heatmap_probs, nms, waypoint_loss, waypoint_targets};

/// The viewpoint graphs of some houses.
pub fn load_graphs(data: &Path, scenes: &[String]) -> Result<BTreeMap<String, ViewpointGraph>> {
    let mut out = BTreeMap::new();
    for s in scenes {
        let p = scene_dir(data, s).join("viewpoints.json");
        let g: ViewpointGraph =
            read_json(&p).map_err(|e| TrainError::Invalid(format!("{}: {e}", p.display())))?;
        if g.viewpoints.is_empty() {
            return Err(TrainError::Invalid(format!(
                "{}: no viewpoints",
                p.display()
            )));
        }
        out.insert(s.clone(), g);
    }
    Ok(out)
}

/// The ego polar coordinates `(angle, distance)` of viewpoint `i`'s neighbours seen from `pose`.
pub fn neighbours_ego(g: &ViewpointGraph, i: usize, pose: &Pose) -> Vec<(f64, f64)> {
    g.neighbours(i)
        .map(|(j, _)| {
            let (f, l) = world_to_ego(pose.position, pose.heading, g.viewpoints[j].position);
            (l.atan2(f).rem_euclid(std::f64::consts::TAU), f.hypot(l))
        })
        .collect()
}

/// Renders the depth panorama at `pose` into `pano`; `None` when the pose is not navigable.
fn render_at(sim: &mut BridgeSimulator, pano: &mut Panorama, pose: Pose) -> Result<Option<Pose>> {
    let Ok(p) = sim.set_pose(pose, "train-waypoints") else {
        return Ok(None);
    };
    sim.panorama(pano)
        .map_err(|e| TrainError::Invalid(e.to_string()))?;
    Ok(Some(p))
}

/// The matched fraction on val viewpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WaypointReport {
    pub viewpoints: usize,
    pub neighbours: usize,
    /// Ground-truth neighbours with a candidate within the radius.
    pub matched: f64,
    /// Candidates within the radius of some neighbour.
    pub precision: f64,
    pub candidates_per_viewpoint: f64,
    pub match_radius_m: f64,
}

/// Scores the predictor on up to `limit` viewpoints of `graphs` (0: all), each seen with a fixed
/// pseudo-random heading.
pub fn evaluate(
    agent: &Agent,
    sim: &mut BridgeSimulator,
    graphs: &BTreeMap<String, ViewpointGraph>,
    limit: usize,
    radius: f64,
) -> Result<WaypointReport> {
    let mut pano = Panorama::new(sim.config());
    let (mut n_vp, mut n_nb, mut hit, mut n_c, mut good_c) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    'outer: for (scene, g) in graphs {
        sim.load_scene(scene)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        for (i, vp) in g.viewpoints.iter().enumerate() {
            if limit > 0 && n_vp >= limit {
                break 'outer;
            }
            let heading = ((i * 7919 + n_vp * 104729) % 360) as f64 * std::f64::consts::PI / 180.0;
            let Some(pose) = render_at(
                sim,
                &mut pano,
                Pose {
                    position: vp.position,
                    heading,
                },
            )?
            else {
                continue;
            };
            let obs = agent.observe_depth(&pano)?;
            let logits = agent.net.waypoint.forward(&obs.unsqueeze(0)?)?;
            let p: Vec<f32> = heatmap_probs(&logits)?.flatten_all()?.to_vec1()?;
            let cands: Vec<[f64; 3]> = nms(&p, &agent.model_cfg.waypoint)?
                .iter()
                .map(|c| {
                    let (f, l) = c.ego();
                    ego_to_world(pose.position, pose.heading, f, l)
                })
                .collect();
            let nb: Vec<[f64; 3]> = g
                .neighbours(i)
                .map(|(j, _)| g.viewpoints[j].position)
                .collect();
            let d = |a: &[f64; 3], b: &[f64; 3]| (a[0] - b[0]).hypot(a[2] - b[2]);
            hit += nb
                .iter()
                .filter(|q| cands.iter().any(|c| d(c, q) <= radius))
                .count();
            good_c += cands
                .iter()
                .filter(|c| nb.iter().any(|q| d(c, q) <= radius))
                .count();
            n_nb += nb.len();
            n_c += cands.len();
            n_vp += 1;
        }
    }
    Ok(WaypointReport {
        viewpoints: n_vp,
        neighbours: n_nb,
        matched: hit as f64 / n_nb.max(1) as f64,
        precision: good_c as f64 / n_c.max(1) as f64,
        candidates_per_viewpoint: n_c as f64 / n_vp.max(1) as f64,
        match_radius_m: radius,
    })
}

/// Trains the predictor and the depth encoder; returns the trainer (checkpoint written).
pub fn train_waypoints(
    agent: &Agent,
    tcfg: &TrainConfig,
    sim: &mut BridgeSimulator,
    train: &BTreeMap<String, ViewpointGraph>,
    dir: &Path,
    session: Session,
    mut progress: impl FnMut(u64, &serde_json::Value),
) -> Result<Trainer> {
    let wc = &tcfg.waypoints;
    if train.is_empty() {
        return Err(TrainError::Invalid(
            "train-waypoints: no train houses".into(),
        ));
    }
    let cfg_json = agent.config_json();
    let mut tr = Trainer::open(
        RunSpec {
            stage: "waypoints",
            dir,
            session,
            schedule: LrSchedule {
                peak: wc.lr,
                warmup: wc.warmup,
                total: wc.iterations,
                floor: 0.05,
            },
            clip: tcfg.clip_norm,
            weight_decay: tcfg.weight_decay,
            seed: wc.seed,
            config_json: &cfg_json,
        },
        &agent.vars,
        select_vars(&agent.vars, &["depth.", "booster.waypoint."], &[]),
    )?;
    let scenes: Vec<&String> = train.keys().collect();
    let mut pano = Panorama::new(sim.config());
    let wp = agent.model_cfg.waypoint.clone();
    while tr.running(wc.iterations) {
        let t0 = Instant::now();
        let scene = scenes[tr.rng.gen_range(0..scenes.len())];
        let g = &train[scene];
        sim.load_scene(scene)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        let (mut depths, mut targets) = (vec![], vec![]);
        let mut tries = 0;
        while depths.len() < wc.batch.max(1) && tries < 20 * wc.batch.max(1) {
            tries += 1;
            let i = tr.rng.gen_range(0..g.viewpoints.len());
            let mut position = g.viewpoints[i].position;
            if tr.rng.gen_bool(0.5) {
                let (r, a): (f64, f64) = (
                    tr.rng.gen_range(0.0..0.5),
                    tr.rng.gen_range(0.0..std::f64::consts::TAU),
                );
                position[0] += r * a.cos();
                position[2] += r * a.sin();
            }
            let heading = tr
                .rng
                .gen_range(-std::f64::consts::PI..std::f64::consts::PI);
            let Some(pose) = render_at(sim, &mut pano, Pose { position, heading })? else {
                continue;
            };
            let (v, h, w) = pano.depth.dim();
            let d: Vec<f32> = pano.depth.iter().copied().collect();
            depths.push(Tensor::from_vec(d, (v, h, w), &agent.device)?);
            targets.push(Tensor::from_vec(
                waypoint_targets(&neighbours_ego(g, i, &pose), &wp),
                (wp.angle_bins, wp.distance_bins),
                &agent.device,
            )?);
        }
        if depths.is_empty() {
            return Err(TrainError::Invalid(format!(
                "train-waypoints: no navigable viewpoint drawn in {scene}"
            )));
        }
        let sim_s = t0.elapsed().as_secs_f64();
        let b = depths.len();
        let depth = Tensor::cat(&depths, 0)?;
        let feats = agent.depth.encode_metres(&depth)?.global;
        let feats = feats.reshape((b, 12, feats.dim(1)?))?;
        let logits = {
            let _dropout = agent.net.dropout().train(tr.dropout_seed());
            agent.net.waypoint.forward(&feats)?
        };
        let loss = waypoint_loss(&logits, &Tensor::stack(&targets, 0)?)?;
        let loss = poison_for_test(loss, tr.iteration)?;
        let forward_s = t0.elapsed().as_secs_f64() - sim_s;
        let s = tr.step(&loss, &format!("{b} panoramas of {scene}"))?;
        let rec = serde_json::json!({
            "loss": s.loss, "loss_waypoint": s.loss, "lr": s.lr, "grad_norm": s.grad_norm,
            "scene": scene, "sim_s": sim_s, "forward_s": forward_s, "backward_s": s.backward_s,
            "optim_s": s.optim_s, "it_s": 1.0 / t0.elapsed().as_secs_f64().max(1e-9),
        });
        tr.log(rec.clone())?;
        if tr.checkpoint_due(wc.checkpoint_every, wc.iterations) {
            tr.checkpoint(&agent.vars)?;
        }
        progress(tr.iteration, &rec);
    }
    Ok(tr)
}
