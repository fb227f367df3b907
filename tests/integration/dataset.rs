//! The generated data set: determinism and structure.

use std::collections::BTreeMap;
use std::path::Path;

use stbooster_scenes::episodes::{load_ground_truth, load_split};
use stbooster_scenes::generate::{
    episodes_dir, generate, scene_dir, GenerateOptions, SPLITS, TRAIN_AUG, VAL_SELECT,
};
use stbooster_scenes::NavGrid;
use stbooster_scenes::P2;

use crate::common::{default_data, small_data, small_options};

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn the_same_seed_gives_byte_identical_files() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    generate(a.path(), &small_options(5), &|_, _| {}).unwrap();
    let mut one_thread = small_options(5);
    one_thread.threads = 1;
    generate(b.path(), &one_thread, &|_, _| {}).unwrap();
    generate(c.path(), &small_options(6), &|_, _| {}).unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert!(fa.len() > 10, "{:?}", fa.keys());
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(
            fb[k] == *v,
            "{k} differs between two runs with the same seed"
        );
    }
    assert!(
        fa.iter().any(|(k, v)| fc.get(k) != Some(v)),
        "another seed gives other files"
    );
}

#[test]
fn the_augmentation_split_changes_no_other_split() {
    let (without, with) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut opts = small_options(5);
    opts.aug_paths_per_house = 0;
    generate(without.path(), &opts, &|_, _| {}).unwrap();
    opts.aug_paths_per_house = 4;
    let manifest = generate(with.path(), &opts, &|_, _| {}).unwrap();
    let (fa, fb) = (files(without.path()), files(with.path()));
    for (k, v) in &fa {
        if k.contains(TRAIN_AUG) || k == "MANIFEST.json" {
            continue;
        }
        assert!(fb[k] == *v, "{k} changed when the augmentation was added");
    }
    let ep = episodes_dir(with.path());
    let aug = load_split(&ep, TRAIN_AUG).unwrap();
    let count = &manifest
        .splits
        .iter()
        .find(|s| s.split == TRAIN_AUG)
        .unwrap();
    assert!(count.trajectories >= 3, "{count:?}");
    assert_eq!(aug.episodes.len(), count.episodes);
    // new paths, in the train houses only
    let ends = |split: &str| -> Vec<(String, [i64; 4])> {
        let q = |p: [f64; 3]| [(p[0] * 1e3) as i64, (p[2] * 1e3) as i64];
        load_split(&ep, split)
            .unwrap()
            .episodes
            .iter()
            .map(|e| {
                let (s, t) = (q(e.start_position), q(e.goals[0].position));
                (e.scene_id.clone(), [s[0], s[1], t[0], t[1]])
            })
            .collect()
    };
    let seen: Vec<_> = [ends("train"), ends("val_seen")].concat();
    let houses: std::collections::BTreeSet<_> = seen.iter().map(|e| e.0.clone()).collect();
    for e in ends(TRAIN_AUG) {
        assert!(houses.contains(&e.0), "{} is not a train house", e.0);
        assert!(!seen.contains(&e), "{e:?} is a train or val_seen path");
    }
}

#[test]
fn episodes_follow_the_spec() {
    let data = small_data();
    for split in SPLITS {
        let file = load_split(&episodes_dir(data), split).unwrap();
        let gt = load_ground_truth(&episodes_dir(data), split).unwrap();
        assert!(!file.episodes.is_empty(), "{split} is empty");
        for ep in &file.episodes {
            let n = ep.reference_path.len();
            assert!((4..=7).contains(&n), "{n} viewpoints");
            assert!((5.0..=20.0).contains(&ep.info.geodesic_distance));
            assert_eq!(ep.goals[0].radius, Some(3.0));
            assert_eq!(ep.instruction.instruction_tokens.len(), 200);
            assert!(ep.instruction.instruction_text.split_whitespace().count() >= 5);
            let g = &gt[&ep.episode_id.to_string()];
            assert_eq!(g.locations.len(), g.actions.len() + 1);
            assert_eq!(*g.actions.last().unwrap(), 0);
            assert_eq!(
                g.forward_steps,
                g.actions.iter().filter(|a| **a == 1).count()
            );
            let last = g.locations.last().unwrap();
            let goal = ep.goals[0].position;
            assert!(
                ((last[0] - goal[0]).powi(2) + (last[2] - goal[2]).powi(2)).sqrt() < 0.5,
                "dense path ends near the goal"
            );
            let grid = NavGrid::load(&scene_dir(data, &ep.scene_id)).unwrap();
            for p in &ep.reference_path {
                assert!(grid.is_navigable(P2::new(p[0], p[2])));
            }
        }
        // several phrasings per path
        let mut by_traj: BTreeMap<String, Vec<&str>> = BTreeMap::new();
        for ep in &file.episodes {
            by_traj
                .entry(ep.trajectory_id.to_string())
                .or_default()
                .push(&ep.instruction.instruction_text);
        }
        assert!(
            by_traj.values().all(|v| v.len() == 2 && v[0] != v[1]),
            "{split}: {by_traj:?}"
        );
    }
    // unseen houses are not train houses, and the val_select houses are none of the others
    let houses = |split: &str| -> std::collections::BTreeSet<String> {
        let f = load_split(&episodes_dir(data), split).unwrap();
        f.episodes.iter().map(|e| e.scene_id.clone()).collect()
    };
    let (train, unseen, test, select) = (
        houses("train"),
        houses("val_unseen"),
        houses("test"),
        houses(VAL_SELECT),
    );
    assert!(train.is_disjoint(&unseen));
    assert!(!select.is_empty());
    for other in [&train, &unseen, &test] {
        assert!(select.is_disjoint(other), "{select:?} / {other:?}");
    }
}

#[test]
fn the_default_set_is_big_enough_to_train_on() {
    let data = default_data();
    let count = |split: &str| {
        let f = load_split(&episodes_dir(&data), split).unwrap();
        let mut houses: Vec<String> = f.episodes.iter().map(|e| e.scene_id.clone()).collect();
        houses.sort();
        houses.dedup();
        (houses.len(), f.episodes.len())
    };
    let (th, te) = count("train");
    let (uh, ue) = count("val_unseen");
    assert!(th >= 40 && te >= 1000, "train: {th} houses, {te} episodes");
    assert!(
        uh >= 8 && ue >= 100,
        "val_unseen: {uh} houses, {ue} episodes"
    );
}

/// Start poses of a split: (scene, start position and rotation in mm / 1e-6) → its trajectories'
/// goals (mm) and instructions.
type Starts = BTreeMap<(String, [i64; 7]), BTreeMap<String, ([i64; 2], Vec<String>)>>;

fn start_poses(data: &Path, split: &str) -> Starts {
    let file = load_split(&episodes_dir(data), split).unwrap();
    let mut out: Starts = BTreeMap::new();
    for e in &file.episodes {
        let p = e.start_position;
        let r = e.start_rotation;
        let key = [
            (p[0] * 1e3).round() as i64,
            (p[1] * 1e3).round() as i64,
            (p[2] * 1e3).round() as i64,
            (r[0] * 1e6).round() as i64,
            (r[1] * 1e6).round() as i64,
            (r[2] * 1e6).round() as i64,
            (r[3] * 1e6).round() as i64,
        ];
        let g = e.goals[0].position;
        let goal = [(g[0] * 1e3).round() as i64, (g[2] * 1e3).round() as i64];
        out.entry((e.scene_id.clone(), key))
            .or_default()
            .entry(e.trajectory_id.to_string())
            .or_insert((goal, vec![]))
            .1
            .push(e.instruction.instruction_text.clone());
    }
    out
}

#[test]
fn most_train_start_poses_lead_to_two_to_four_goals_told_apart_by_words_only() {
    let dir = tempfile::tempdir().unwrap();
    let opts = GenerateOptions {
        seed: 7,
        train_houses: 8,
        val_unseen_houses: 1,
        test_houses: 1,
        aug_paths_per_house: 8,
        val_select_houses: 1,
        ..GenerateOptions::default()
    };
    let manifest = generate(dir.path(), &opts, &|_, _| {}).unwrap();
    for split in ["train", TRAIN_AUG] {
        let starts = start_poses(dir.path(), split);
        let paths: usize = starts.values().map(BTreeMap::len).sum();
        let shared = starts.values().filter(|t| t.len() >= 2).count();
        assert!(
            shared * 2 >= starts.len(),
            "{split}: {shared} of {} start poses shared",
            starts.len()
        );
        // the split keeps its size: about the 8 paths per house it was asked for
        assert!(
            paths * 10 >= opts.train_houses * 8 * 9,
            "{split}: {paths} paths"
        );
        for ((scene, _), trajs) in &starts {
            assert!(
                trajs.len() <= 4,
                "{scene}: {} goals from one start",
                trajs.len()
            );
            let goals: Vec<[i64; 2]> = trajs.values().map(|t| t.0).collect();
            for (i, a) in goals.iter().enumerate() {
                for b in &goals[i + 1..] {
                    let d = (((a[0] - b[0]).pow(2) + (a[1] - b[1]).pow(2)) as f64).sqrt();
                    assert!(
                        d > 3000.0,
                        "{scene}: goals {a:?} and {b:?} are {d} mm apart"
                    );
                }
            }
            // each path its own three phrasings, none shared with another goal of the start
            let mut all: Vec<&String> = trajs.values().flat_map(|t| &t.1).collect();
            assert!(trajs.values().all(|t| t.1.len() == 3));
            let n = all.len();
            all.sort();
            all.dedup();
            assert_eq!(all.len(), n, "{scene}: an instruction repeats across goals");
        }
        let count = manifest.splits.iter().find(|s| s.split == split).unwrap();
        assert_eq!(count.start_poses, starts.len(), "{count:?}");
        assert_eq!(count.shared_start_poses, shared, "{count:?}");
        assert_eq!(count.trajectories, paths);
    }
    // without the option, one path per start as before
    let off = tempfile::tempdir().unwrap();
    generate(
        off.path(),
        &GenerateOptions {
            shared_starts: false,
            ..opts.clone()
        },
        &|_, _| {},
    )
    .unwrap();
    let starts = start_poses(off.path(), "train");
    assert!(starts.values().all(|t| t.len() == 1));
    // val_seen / val_unseen / test / val_select do not depend on the option
    for split in ["val_seen", "val_unseen", "test", VAL_SELECT] {
        for name in [format!("{split}.json.gz"), format!("{split}_gt.json.gz")] {
            let rel = Path::new(split).join(&name);
            let a = std::fs::read(episodes_dir(dir.path()).join(&rel)).unwrap();
            let b = std::fs::read(episodes_dir(off.path()).join(&rel)).unwrap();
            assert!(a == b, "{} depends on shared_starts", rel.display());
        }
    }
}

/// SHA-256 (hex) of `bytes`.
fn sha256(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The default set's val_seen, val_unseen and test files as generator version 1 (commit 12360a7,
/// `stbooster scenes generate --out data --seed 7`) wrote them: every result stays comparable.
const VERSION_1_DIGESTS: &[(&str, &str)] = &[
    (
        "episodes/val_seen/val_seen.json.gz",
        "0792e9b9a3de678ccc003ab4f934daa7ccd10bea75ff2267861c92ecc8062cf7",
    ),
    (
        "episodes/val_seen/val_seen_gt.json.gz",
        "146a0b73acb504291b6f97cc03465a229a0f60b2fbe27867441baa9e9ab33083",
    ),
    (
        "episodes/val_unseen/val_unseen.json.gz",
        "4c290039f406ae5b5cac24f44c2fbb1fbd6e861b30c4581365fb9a0e788c8899",
    ),
    (
        "episodes/val_unseen/val_unseen_gt.json.gz",
        "c00482a0d75a4bc573220850713b0877475f28b1d3f3b1e87fef979ed3857739",
    ),
    (
        "episodes/test/test.json.gz",
        "cdb49148892ca09dea5b96ce89f94b396f6d6088ebd9618da7f59219a3eb6939",
    ),
    (
        "episodes/test/test_gt.json.gz",
        "c0205296540e04c6483021336a774c6546bbfeeea19ce70899e2f3ec21eb9c42",
    ),
    (
        "scenes of val_unseen and test",
        "9f00271c7da67e148269b468bc5fca33aa43fbcb6df3a8aa0c5ff14cd67daa92",
    ),
];

#[test]
fn val_seen_val_unseen_and_test_keep_the_bytes_of_generator_version_1() {
    let dir = tempfile::tempdir().unwrap();
    let opts = GenerateOptions::default();
    let manifest = generate(dir.path(), &opts, &|_, _| {}).unwrap();
    let data = dir.path();
    let mut digests: Vec<(String, String)> = vec![];
    for split in ["val_seen", "val_unseen", "test"] {
        for name in [format!("{split}.json.gz"), format!("{split}_gt.json.gz")] {
            let rel = format!("episodes/{split}/{name}");
            digests.push((
                rel.clone(),
                sha256(&std::fs::read(data.join(&rel)).unwrap()),
            ));
        }
    }
    // the val_unseen and test houses' scene files, in scene order, as one digest
    let mut scenes: Vec<String> = vec![];
    for split in ["val_unseen", "test"] {
        let f = load_split(&episodes_dir(data), split).unwrap();
        scenes.extend(f.episodes.iter().map(|e| e.scene_id.clone()));
    }
    scenes.sort();
    scenes.dedup();
    let mut all = vec![];
    for s in &scenes {
        for (name, bytes) in files(&scene_dir(data, s)) {
            all.extend(format!("{s}/{name}\n").into_bytes());
            all.extend(bytes);
        }
    }
    digests.push(("scenes of val_unseen and test".into(), sha256(&all)));
    let want: Vec<(String, String)> = VERSION_1_DIGESTS
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
    assert_eq!(digests, want, "{:#?}", manifest.splits);
}

/// The fuzz loop of issue 19 as a test: a deterministic set of byte-level mutations of a real
/// generated episode file (bytes replaced, deleted, inserted, the file cut short) and of its
/// values (extreme positions, negative distances and radii, repeated ids). Each one either
/// loads or fails with an error naming the file; each episode that loads goes through what an
/// evaluation does with it before the agent (reset, geodesic distance, the follower, the
/// picture), where a position outside its scene is that episode's error. Nothing panics.
#[test]
fn mutated_episode_files_load_or_fail_clearly_and_never_panic() {
    use std::collections::HashMap;
    use std::io::Write;

    use stbooster::eval::pictures::draw_episode;
    use stbooster::eval::record::EpisodeRecord;
    use stbooster_scenes::episodes::{read_json, split_paths};
    use stbooster_simbridge::{BridgeSimulator, Simulator, TopDown};

    let data = small_data();
    let (src, _) = split_paths(&episodes_dir(data), "val_unseen");
    let mut base: serde_json::Value = read_json(&src).unwrap();
    base["episodes"].as_array_mut().unwrap().truncate(2);
    let text = serde_json::to_vec(&base).unwrap();

    // xorshift: the same mutations on every run
    let mut state: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let bytes: &[u8] = b"\"{}[],:-.e+0123456789 \x00\xff";
    let inserts: [&[u8]; 10] = [
        b"1e308",
        b"-1e308",
        b"-1",
        b"0",
        b"\"x\"",
        b"null",
        b"[",
        b"}",
        b",",
        b"99999999999",
    ];
    let mut mutants: Vec<(String, Vec<u8>)> = vec![];
    for k in 0..240 {
        let mut m = text.clone();
        let at = (next() % m.len() as u64) as usize;
        let what = match k % 4 {
            0 => {
                m[at] = bytes[(next() % bytes.len() as u64) as usize];
                "replaced"
            }
            1 => {
                m.remove(at);
                "deleted"
            }
            2 => {
                let ins = inserts[(next() % inserts.len() as u64) as usize];
                m.splice(at..at, ins.iter().copied());
                "inserted at"
            }
            _ => {
                m.truncate(at);
                "cut at"
            }
        };
        mutants.push((format!("byte {at} {what}"), m));
    }
    // values: (JSON pointer, value, the field the refusal must name: at load or at reset)
    let values: [(&str, serde_json::Value, &str); 10] = [
        (
            "/episodes/0/goals/0/position/0",
            1e308.into(),
            "goals[0].position",
        ),
        (
            "/episodes/0/goals/0/position/2",
            (-1e308).into(),
            "goals[0].position",
        ),
        (
            "/episodes/1/reference_path/1/2",
            1e308.into(),
            "reference_path[1]",
        ),
        (
            "/episodes/1/reference_path/0/0",
            (-1e6).into(),
            "reference_path[0]",
        ),
        (
            "/episodes/0/start_position/0",
            1e308.into(),
            "start_position",
        ),
        (
            "/episodes/0/start_position/1",
            1e308.into(),
            "start_position",
        ),
        (
            "/episodes/1/info/geodesic_distance",
            (-1.0).into(),
            "info.geodesic_distance",
        ),
        (
            "/episodes/0/goals/0/radius",
            (-3.0).into(),
            "goals[0].radius",
        ),
        (
            "/episodes/1/episode_id",
            base["episodes"][0]["episode_id"].clone(),
            "episode_id",
        ),
        (
            "/episodes/0/start_position/1",
            500.0.into(),
            "start_position",
        ),
    ];
    let mut named: Vec<(usize, &str)> = vec![];
    for (ptr, v, field) in &values {
        let mut f = base.clone();
        *f.pointer_mut(ptr).unwrap() = v.clone();
        named.push((mutants.len(), field));
        mutants.push((format!("{ptr} = {v}"), serde_json::to_vec(&f).unwrap()));
    }

    let dir = tempfile::tempdir().unwrap();
    let (path, _) = split_paths(dir.path(), "fuzz");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut sim = BridgeSimulator::new(&crate::common::tiny(), data).unwrap();
    let mut tops: HashMap<String, TopDown> = HashMap::new();
    let (mut loaded, mut refused, mut episode_errors) = (0, 0, 0);
    for (i, (what, m)) in mutants.iter().enumerate() {
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        enc.write_all(m).unwrap();
        std::fs::write(&path, enc.finish().unwrap()).unwrap();
        let want = named.iter().find(|(j, _)| *j == i).map(|(_, f)| *f);
        let file = match load_split(dir.path(), "fuzz") {
            Ok(f) => f,
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains("fuzz.json.gz"), "{what}: {e}");
                if let Some(field) = want {
                    assert!(e.contains(field), "{what}: {e}");
                }
                refused += 1;
                continue;
            }
        };
        loaded += 1;
        let mut errors = vec![];
        for ep in &file.episodes {
            let goal = ep.goals[0].position;
            match sim.reset(ep) {
                Ok(_) => {
                    let d = sim.geodesic_distance(ep.start_position, goal).unwrap();
                    assert!(d >= 0.0, "{what}: {d}");
                    sim.next_action(goal).unwrap();
                }
                Err(e) => errors.push(e.to_string()),
            }
            if !tops.contains_key(&ep.scene_id) && sim.load_scene(&ep.scene_id).is_ok() {
                tops.insert(ep.scene_id.clone(), sim.topdown(200).unwrap());
            }
            if let Some(td) = tops.get(&ep.scene_id) {
                let rec = EpisodeRecord::empty(ep, None);
                let radius = ep.goals[0].radius.unwrap_or(3.0);
                draw_episode(td, &ep.reference_path, goal, radius, &rec);
            }
        }
        if let Some(field) = want {
            assert!(
                errors
                    .iter()
                    .any(|e| e.contains(field) && e.contains("outside the scene")),
                "{what}: {errors:?}"
            );
        }
        episode_errors += errors.len();
    }
    // the set exercises both outcomes
    assert!(
        loaded >= 20 && refused >= 100,
        "{loaded} loaded, {refused} refused"
    );
    assert!(episode_errors >= 4, "{episode_errors}");
}
