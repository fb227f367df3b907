//! Fixtures shared by the integration tests.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use stbooster_scenes::episodes::{Episode, EpisodeInfo, Goal, Id, Instruction};
use stbooster_scenes::generate::{generate, GenerateOptions};
use stbooster_scenes::geometry::{heading_to_quat, Footprint, Rect};
use stbooster_scenes::NavGrid;
use stbooster_simbridge::SimConfig;

/// The test simulator settings: `configs/tiny.toml`.
pub fn tiny() -> SimConfig {
    stbooster::config::Config::load(&repo().join("configs/tiny.toml"))
        .expect("configs/tiny.toml")
        .sim
}

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Options of the small generated set the tests share.
pub fn small_options(seed: u64) -> GenerateOptions {
    GenerateOptions {
        seed,
        train_houses: 1,
        val_unseen_houses: 2,
        test_houses: 1,
        train_paths_per_house: 2,
        val_seen_paths_per_house: 1,
        eval_paths_per_house: 2,
        aug_paths_per_house: 1,
        instructions_per_path: 2,
        // one path per start, as generator version 1: tests written against this set's train
        // instructions (the probe's direction words) keep their episodes; shared starts have
        // their own test (dataset.rs)
        shared_starts: false,
        val_select_houses: 1,
        val_select_paths_per_house: 2,
        ..GenerateOptions::default()
    }
}

/// A small generated data set, made once per test run.
pub fn small_data() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir").keep();
        generate(&dir, &small_options(11), &|_, _| {}).expect("generate small set");
        dir
    })
}

/// The default data set that ./scripts/setup generates (the test command generates it first).
pub fn default_data() -> PathBuf {
    let d = repo().join("data");
    assert!(
        d.join("MANIFEST.json").is_file(),
        "the default scene set is missing at {}: run ./scripts/test (or ./scripts/setup), which generates it",
        d.display()
    );
    d
}

pub const ROOM_HALF_M: f64 = 2.0;

/// A closed 4 m × 4 m room centred on the origin, one colour per wall: the wall at −z (straight
/// ahead at heading 0) red, −x (to the left) green, +z blue, +x yellow. Written as a scene
/// directory under `data/scenes/room` of a fresh data dir, with its navigation grid.
pub fn room_data() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = dir.path().join("scenes").join("room");
    std::fs::create_dir_all(&scene).expect("mkdir");
    let h = ROOM_HALF_M;
    let t = 0.05;
    // MuJoCo frame: (x, −z, y)
    let xml = format!(
        r#"<mujoco model="room">
  <worldbody>
    <light directional="true" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="box" pos="0 0 -0.005" size="{e} {e} 0.005" rgba="0.5 0.5 0.5 1" contype="0" conaffinity="0"/>
    <geom name="north" type="box" pos="0 {n} 1.5" size="{e} {t} 1.5" rgba="0.9 0.05 0.05 1" contype="0" conaffinity="2"/>
    <geom name="south" type="box" pos="0 -{n} 1.5" size="{e} {t} 1.5" rgba="0.05 0.05 0.9 1" contype="0" conaffinity="2"/>
    <geom name="west" type="box" pos="-{n} 0 1.5" size="{t} {e} 1.5" rgba="0.05 0.9 0.05 1" contype="0" conaffinity="2"/>
    <geom name="east" type="box" pos="{n} 0 1.5" size="{t} {e} 1.5" rgba="0.9 0.9 0.05 1" contype="0" conaffinity="2"/>
  </worldbody>
</mujoco>
"#,
        e = h + 2.0 * t,
        n = h + t,
        t = t
    );
    std::fs::write(scene.join("house.xml"), xml).expect("write xml");
    let o = h + 2.0 * t;
    let walls = [
        Rect::new(-o, -o, o, -h),
        Rect::new(-o, h, o, o),
        Rect::new(-o, -o, -h, o),
        Rect::new(h, -o, o, o),
    ]
    .map(|rect| Footprint::Rect { rect });
    NavGrid::rasterize(Rect::new(-h, -h, h, h), &walls, 0.05, 0.1, 0.2)
        .save(&scene)
        .expect("save grid");
    dir
}

/// An episode in the room fixture starting at `(x, z)` with `heading` (radians).
pub fn room_episode(x: f64, z: f64, heading: f64) -> Episode {
    Episode {
        episode_id: Id::Str("room-1".into()),
        trajectory_id: Id::Int(1),
        scene_id: "room".into(),
        start_position: [x, 0.0, z],
        start_rotation: heading_to_quat(heading),
        info: EpisodeInfo {
            geodesic_distance: 1.0,
        },
        goals: vec![Goal {
            position: [1.0, 0.0, 1.0],
            radius: Some(3.0),
        }],
        instruction: Instruction {
            instruction_text: "walk to the blue wall".into(),
            instruction_tokens: vec![],
        },
        reference_path: vec![[x, 0.0, z], [1.0, 0.0, 1.0]],
    }
}

/// `configs/tiny.toml` plus `extra` (the `[eval]` and `[train]` tables), written into `dir`. The
/// feature cache goes into `dir` too.
pub fn tiny_config(dir: &Path, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(repo().join("configs/tiny.toml")).unwrap();
    let p = dir.join("tiny-train.toml");
    let cache = dir.join("cache");
    std::fs::write(
        &p,
        format!(
            "{base}\n[train]\ncache_dir = \"{}\"\n{extra}",
            cache.display()
        ),
    )
    .unwrap();
    p
}

/// A checkpoint's tensors by name, as f32 (training checkpoints are F32).
pub fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, Vec<f32>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            (
                n,
                v.data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Every file under `dir`, depth first (none when `dir` is missing).
pub fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Two checkpoints of one run made by different numbers of ranks (MPI's or `--ranks`): every variable whose
/// gradient is above rounding has the same weights within 1e-6 and the same first moments within
/// 1e-4 of their largest; the others' gradients are 0 in exact arithmetic (an attention key's
/// bias, a bias under a softmax), rounding noise that Adam scales to steps of the learning rate's
/// size whatever the order of its sums.
pub fn same_up_to_sum_order(one: &Path, two: &Path) {
    same_up_to(one, two, 1e-6, 1e-4);
}

/// [`same_up_to_sum_order`] with its bounds given: the weights within `weight_tol` (absolute),
/// the first moments within `moment_tol` of their largest.
pub fn same_up_to(one: &Path, two: &Path, weight_tol: f32, moment_tol: f32) {
    let (a, b) = (weights(one), weights(two));
    let get = |t: &[(String, Vec<f32>)], n: &str| t.iter().find(|x| x.0 == n).map(|x| x.1.clone());
    let amax = |v: &[f32]| v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let dmax = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()))
    };
    let (mut checked, mut noise) = (0, 0);
    let (mut worst_w, mut worst_m) = (0.0f32, 0.0f32);
    for (name, x) in a.iter().filter(|t| !t.0.starts_with("optim.")) {
        let y = get(&b, name).unwrap();
        let Some(m1) = get(&a, &format!("optim.m.{name}")) else {
            assert_eq!(x, &y, "{name}: not trained, unchanged");
            continue;
        };
        let m2 = get(&b, &format!("optim.m.{name}")).unwrap();
        if amax(&m1) <= 1e-8 {
            noise += 1;
            continue;
        }
        checked += 1;
        worst_w = worst_w.max(dmax(x, &y));
        worst_m = worst_m.max(dmax(&m1, &m2) / amax(&m1));
    }
    eprintln!("{checked} variables checked, {noise} at rounding; weights within {worst_w:e}, moments within {worst_m:e}");
    assert!(
        checked >= 100 && noise * 4 <= checked,
        "{checked} variables checked, {noise} at rounding"
    );
    assert!(worst_w <= weight_tol, "weights differ by {worst_w}");
    assert!(
        worst_m <= moment_tol,
        "first moments differ by {worst_m} of their largest"
    );
}

/// The data-parallel tests' pretraining: 4 steps of 4 rollouts with per-rollout streams, HSAP
/// with GAHP from its pass (MPI ranks in `mpi.rs`, thread ranks in `train.rs`).
pub const DATA_PARALLEL: &str = r#"
[eval]
candidates = "oracle"

[train.pretrain]
iterations = 4
lr = 1e-3
warmup = 1
checkpoint_every = 2
batch = 4
rollout_streams = true
mlm = 0.0
hsap = 1.0
gahp = 0.0
gahp_with_hsap = 1.0
train_text = false
"#;
