//! The training commands end to end on the tiny config and the small generated set: a tiny model
//! overfits a handful of episodes and then navigates them; a run killed mid-way and resumed ends
//! with the same weights as an uninterrupted one; a NaN stops the run with its last checkpoint
//! intact; the waypoint and fine-tuning commands run, log and checkpoint.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use stbooster::eval::record::Summary;
use stbooster::train::state::{read_log, read_meta, CHECKPOINT, LOG};

use crate::common::{
    repo, same_up_to, same_up_to_sum_order, small_data, tiny_config, walk, weights, DATA_PARALLEL,
};

fn stbooster() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stbooster"))
}

fn run(cmd: &str, config: &Path, args: &[&str]) -> std::process::Output {
    stbooster()
        .arg(cmd)
        .arg("--config")
        .arg(config)
        .arg("--data")
        .arg(small_data())
        .args(args)
        .args(["--log", "warn"])
        .output()
        .unwrap()
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

const OVERFIT: &str = r#"
[eval]
candidates = "oracle"

[train.pretrain]
iterations = 120
lr = 2e-3
warmup = 5
checkpoint_every = 40
mlm = 0.0
hsap = 1.0
gahp = 0.0
train_text = false
"#;

/// HSAP loss falls by ≥ 90% on the small set's train episodes, and the agent then succeeds on them.
#[test]
fn a_tiny_config_overfits_a_handful_of_episodes_and_then_navigates_them() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), OVERFIT);
    let out = d.path().join("run");
    ok(&run("pretrain", &cfg, &["--out", out.to_str().unwrap()]));
    let log = read_log(&out.join(LOG)).unwrap();
    assert_eq!(log.len(), 120);
    let loss: Vec<f64> = log
        .iter()
        .map(|r| r["loss_hsap"].as_f64().unwrap())
        .collect();
    let first: f64 = loss[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = loss[loss.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(last <= 0.1 * first, "HSAP loss {first:.3} → {last:.3}");
    assert!(out.join("plots/loss_hsap.png").is_file());
    let ev = d.path().join("eval");
    let o = stbooster()
        .args([
            "eval",
            "--split",
            "train",
            "--agent",
            "stbooster",
            "--candidates",
            "oracle",
            // the fused logits' argmax, which HSAP trains: the paper's inference rule (the graph
            // expert first) can differ from it where the graph expert alone prefers an old ghost
            "--expert",
            "fused",
        ])
        .arg("--config")
        .arg(&cfg)
        .arg("--data")
        .arg(small_data())
        .arg("--checkpoint")
        .arg(out.join("model.safetensors"))
        .arg("--out")
        .arg(&ev)
        .args(["--log", "warn"])
        .output()
        .unwrap();
    ok(&o);
    let s: Summary =
        serde_json::from_str(&std::fs::read_to_string(ev.join("metrics.json")).unwrap()).unwrap();
    assert!(
        s.mean.SR >= 0.99,
        "SR on the episodes it was trained on: {}",
        s.mean.SR
    );
}

// feature dropout and the experts' losses on: the masks come from the run's RNG, so resume
// must restore it exactly
const SHORT: &str = r#"
feat_dropout = 0.3
expert_loss = 1.0
[eval]
candidates = "oracle"

[train.pretrain]
iterations = 12
lr = 1e-3
warmup = 2
checkpoint_every = 1
mlm = 1.0
hsap = 1.0
gahp = 1.0
"#;

/// A pretraining run killed with SIGKILL mid-way and resumed ends with the weights of an
/// uninterrupted run, bit for bit, and the same log.
#[test]
fn a_killed_and_resumed_pretraining_run_equals_an_uninterrupted_one() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), SHORT);
    // from a trained predictor, as the pipeline runs: the resumed run must read the cache (and
    // the rollouts) of the weights it resumes, not those of a fresh build's seeded predictor
    let wp = d.path().join("wp");
    ok(&run(
        "train-waypoints",
        &cfg,
        &["--out", wp.to_str().unwrap(), "--iterations", "2"],
    ));
    let init = wp.join("model.safetensors");
    let init = init.to_str().unwrap();
    let whole = d.path().join("whole");
    ok(&run(
        "pretrain",
        &cfg,
        &["--out", whole.to_str().unwrap(), "--init", init],
    ));
    let cut = d.path().join("cut");
    let mut child = stbooster()
        .arg("pretrain")
        .arg("--config")
        .arg(&cfg)
        .arg("--data")
        .arg(small_data())
        .arg("--out")
        .arg(&cut)
        .args(["--init", init])
        .args(["--log", "warn"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    // kill it once a few iterations are checkpointed (every iteration is)
    loop {
        let it = read_meta(&cut.join(CHECKPOINT))
            .map(|m| m.iteration)
            .unwrap_or(0);
        if it >= 4 || t.elapsed() > Duration::from_secs(300) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let at = read_meta(&cut.join(CHECKPOINT)).unwrap().iteration;
    assert!(at < 12, "the run finished before it was killed ({at})");
    ok(&run("pretrain", &cfg, &["--resume", cut.to_str().unwrap()]));
    // one feature cache: the resumed run's key is that of the predictor it resumes
    let keys: Vec<_> = std::fs::read_dir(d.path().join("cache"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(keys.len(), 1, "feature caches {keys:?}");
    let (a, b) = (
        weights(&whole.join("model.safetensors")),
        weights(&cut.join("model.safetensors")),
    );
    assert_eq!(a.len(), b.len());
    let differ: Vec<&String> = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| x != y)
        .map(|(x, _)| &x.0)
        .collect();
    assert!(differ.is_empty(), "resumed weights differ in {differ:?}");
    let strip = |v: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
        v.into_iter()
            .map(|mut r| {
                let o = r.as_object_mut().unwrap();
                for k in ["forward_s", "backward_s", "optim_s", "it_s"] {
                    o.remove(k);
                }
                r
            })
            .collect()
    };
    assert_eq!(
        strip(read_log(&whole.join(LOG)).unwrap()),
        strip(read_log(&cut.join(LOG)).unwrap())
    );
}

/// A NaN in one batch stops the run, names the batch, and leaves the last checkpoint loadable
/// at the iteration before it; resuming then finishes the run.
#[test]
fn a_nan_stops_the_run_without_corrupting_the_last_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), SHORT);
    let out = d.path().join("run");
    let o = stbooster()
        .arg("pretrain")
        .arg("--config")
        .arg(&cfg)
        .arg("--data")
        .arg(small_data())
        .arg("--out")
        .arg(&out)
        .args(["--log", "warn"])
        .env("STBOOSTER_TEST_NAN_AT", "5")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("iteration 5") && err.contains("train episode") && err.contains("loss is NaN"),
        "{err}"
    );
    let meta = read_meta(&out.join(CHECKPOINT)).unwrap();
    assert_eq!(meta.iteration, 5);
    let w = weights(&out.join(CHECKPOINT));
    assert!(w.iter().all(|(_, v)| v.iter().all(|x| x.is_finite())));
    ok(&run("pretrain", &cfg, &["--resume", out.to_str().unwrap()]));
    assert_eq!(read_meta(&out.join(CHECKPOINT)).unwrap().iteration, 12);
}

/// `train.pretrain.splits` adds the generator's augmentation split: its teacher rollouts are
/// recorded into the cache beside train's; an evaluation split is refused by name.
#[test]
fn pretraining_reads_the_augmentation_split_and_refuses_an_evaluation_one() {
    use stbooster_scenes::episodes::load_split;
    use stbooster_scenes::generate::{episodes_dir, TRAIN_AUG};
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), SHORT);
    let out = d.path().join("run");
    let both = r#"train.pretrain.splits=["train", "train_aug"]"#;
    let args = [
        "--out",
        out.to_str().unwrap(),
        "--iterations",
        "2",
        "--set",
        both,
    ];
    ok(&run("pretrain", &cfg, &args));
    let key = std::fs::read_dir(d.path().join("cache"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    for split in ["train", TRAIN_AUG] {
        let recorded =
            std::fs::read_to_string(key.join(format!("rollouts/v2/{split}-oracle.jsonl")))
                .unwrap()
                .lines()
                .count();
        let episodes = load_split(&episodes_dir(small_data()), split)
            .unwrap()
            .episodes
            .len();
        assert!(episodes > 0);
        assert_eq!(recorded, episodes, "{split}");
    }
    // the two splits' episode ids overlap: the log names each iteration's split
    for rec in read_log(&out.join(LOG)).unwrap() {
        let split = rec["split"].as_str().unwrap_or_default();
        assert!(["train", TRAIN_AUG].contains(&split), "{rec}");
    }
    let bad = d.path().join("bad");
    let leak = r#"train.pretrain.splits=["train", "val_unseen"]"#;
    let o = run(
        "pretrain",
        &cfg,
        &["--out", bad.to_str().unwrap(), "--set", leak],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("train.pretrain.splits")
            && err.contains("\"val_unseen\" is not a training split"),
        "{err}"
    );
}

/// A checkpoint of another config is refused by `--init`, naming the field.
#[test]
fn init_from_another_config_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), SHORT);
    let other = tiny_config(
        &{
            let p = d.path().join("o");
            std::fs::create_dir_all(&p).unwrap();
            p
        },
        SHORT,
    );
    let text = std::fs::read_to_string(&other)
        .unwrap()
        .replacen("hidden = 32", "hidden = 48", 1);
    std::fs::write(&other, text).unwrap();
    let ck = d.path().join("other.safetensors");
    ok(&stbooster()
        .arg("init-checkpoint")
        .arg("--config")
        .arg(&other)
        .arg("--out")
        .arg(&ck)
        .output()
        .unwrap());
    let o = run(
        "pretrain",
        &cfg,
        &[
            "--init",
            ck.to_str().unwrap(),
            "--out",
            d.path().join("r").to_str().unwrap(),
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("another config") && err.contains("hidden"),
        "{err}"
    );
    // an ablation variant (`--set model.ablation.*`) starts from the full model's checkpoint
    let full = d.path().join("full.safetensors");
    ok(&stbooster()
        .arg("init-checkpoint")
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&full)
        .output()
        .unwrap());
    let variant = d.path().join("graph-only");
    ok(&run(
        "pretrain",
        &cfg,
        &[
            "--init",
            full.to_str().unwrap(),
            "--set",
            "model.ablation.expert=graph",
            "--set",
            "model.ablation.mgaf=false",
            // no weight depends on the token limit
            "--set",
            "encoders.text.max_tokens=47",
            "--iterations",
            "2",
            "--out",
            variant.to_str().unwrap(),
        ],
    ));
    let meta =
        stbooster::model::checkpoint::read_config(&variant.join("model.safetensors")).unwrap();
    assert!(
        meta.contains(r#""ablation":{"expert":"graph","mgaf":false}"#)
            && meta.contains(r#""text_max_tokens":47"#),
        "{meta}"
    );
}

/// `train-waypoints` trains, reports the matched fraction, and writes its files.
#[test]
fn train_waypoints_runs_and_reports_the_matched_fraction() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "[train.waypoints]\niterations = 6\nbatch = 2\ncheckpoint_every = 3\nval_viewpoints = 10\n",
    );
    let out = d.path().join("wp");
    let o = run("train-waypoints", &cfg, &["--out", out.to_str().unwrap()]);
    ok(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("matched within 1 m"), "{stdout}");
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("waypoints.json")).unwrap())
            .unwrap();
    let m = rep["trained"]["matched"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&m));
    assert_eq!(rep["trained"]["viewpoints"].as_u64(), Some(10));
    let log = read_log(&out.join(LOG)).unwrap();
    assert_eq!(log.len(), 6);
    assert!(log
        .iter()
        .all(|r| r["loss_waypoint"].as_f64().unwrap().is_finite()));
    assert_eq!(read_meta(&out.join(CHECKPOINT)).unwrap().stage, "waypoints");
}

/// `finetune` runs online with the sample-ratio schedule, validates and keeps the best weights.
#[test]
fn finetune_runs_online_validates_and_keeps_the_best() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "feat_dropout = 0.3\nexpert_loss = 1.0\n[eval]\ncandidates = \"oracle\"\n[train.finetune]\niterations = 4\nteacher_interval = 2\nval_every = 2\nval_episodes = 1\ncheckpoint_every = 2\ntrain_text = false\n",
    );
    let out = d.path().join("ft");
    ok(&run("finetune", &cfg, &["--out", out.to_str().unwrap()]));
    let log = read_log(&out.join(LOG)).unwrap();
    assert_eq!(log.len(), 4);
    let ratios: Vec<f64> = log
        .iter()
        .map(|r| r["teacher_ratio"].as_f64().unwrap())
        .collect();
    assert_eq!(ratios, vec![0.75, 0.75, 0.5625, 0.5625]);
    assert!(log[1]["val_SR"].is_number() && log[3]["val_SR"].is_number());
    assert!(out.join("best.safetensors").is_file());
    assert_eq!(read_meta(&out.join(CHECKPOINT)).unwrap().stage, "finetune");
    // resuming a finished run adds nothing and succeeds
    ok(&run("finetune", &cfg, &["--resume", out.to_str().unwrap()]));
    assert_eq!(read_log(&out.join(LOG)).unwrap().len(), 4);
    // a pretraining run cannot resume a fine-tuning directory
    let o = run("pretrain", &cfg, &["--resume", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("a `finetune` run"));
    // regression (issue 19): another --set or --episodes silently mixed two runs
    for (args, named) in [
        (&["--set", "train.finetune.lr=0.5"][..], "--set"),
        (&["--episodes", "3"][..], "--episodes"),
    ] {
        let mut all = vec!["--resume", out.to_str().unwrap()];
        all.extend_from_slice(args);
        let o = run("finetune", &cfg, &all);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{e}");
        assert!(e.contains(&format!("started with {named}")), "{e}");
    }
}

/// Regression (issue 19): `--resume` on a directory without a checkpoint built the whole
/// feature cache before refusing.
#[test]
fn resume_without_a_checkpoint_is_refused_before_anything_is_built() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), SHORT);
    let empty = d.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    for cmd in ["pretrain", "finetune"] {
        let t = Instant::now();
        let o = run(cmd, &cfg, &["--resume", empty.to_str().unwrap()]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && e.contains("nothing to resume"),
            "{e}"
        );
        assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
    }
    assert!(
        !d.path().join("cache").exists(),
        "no feature cache was built"
    );
}

/// MLM conditioned on the maps trains with the text encoder frozen: its loss falls on the small
/// set's train episodes and the masked-word accuracy is logged; with `mlm_context = "text"` a
/// frozen encoder is refused, saying what to change.
#[test]
fn mlm_over_the_maps_learns_with_a_frozen_text_encoder() {
    let d = tempfile::tempdir().unwrap();
    let train = r#"
[train.pretrain]
iterations = 80
lr = 3e-3
warmup = 5
checkpoint_every = 80
mlm = 1.0
hsap = 0.0
gahp = 0.0
train_text = false
"#;
    let cfg = tiny_config(d.path(), train);
    let out = d.path().join("text");
    let o = run("pretrain", &cfg, &["--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("train_text") && err.contains("mlm_context"),
        "{err}"
    );
    let out = d.path().join("maps");
    let o = run(
        "pretrain",
        &cfg,
        &[
            "--out",
            out.to_str().unwrap(),
            "--set",
            "model.mlm_context=\"maps\"",
        ],
    );
    ok(&o);
    let log = read_log(&out.join(LOG)).unwrap();
    let loss: Vec<f64> = log
        .iter()
        .map(|r| r["loss_mlm"].as_f64().unwrap())
        .collect();
    assert!(log.iter().all(|r| r["mlm_acc"].is_number()));
    let n = loss.len();
    assert!(n >= 70, "{n} MLM iterations logged");
    let first: f64 = loss[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = loss[n - 10..].iter().sum::<f64>() / 10.0;
    // from the uniform guess (ln 30522 ≈ 10.3) to below the words' frequencies in 80 iterations
    assert!(last <= 0.75 * first, "MLM loss {first:.3} → {last:.3}");
    let w = weights(&out.join("model.safetensors"));
    assert!(w.iter().any(|(k, _)| k.starts_with("mlm.graph.0.")));
}

/// Instruction contrast (`train.pretrain.contrast`) on the small set's train episodes: the
/// policy learns to tell a rollout's own instruction from another path's by the likelihood of
/// the teacher's actions (the log-likelihood ratio, logged as `contrast_ratio`, grows and ends
/// positive on most draws), and the plots carry it.
#[test]
fn instruction_contrast_learns_to_tell_the_instructions_apart() {
    let d = tempfile::tempdir().unwrap();
    let train = r#"
[eval]
candidates = "oracle"

[train.pretrain]
iterations = 80
lr = 2e-3
warmup = 5
checkpoint_every = 80
mlm = 0.0
hsap = 0.0
gahp = 0.0
contrast = 1.0
train_text = false
"#;
    let cfg = tiny_config(d.path(), train);
    let out = d.path().join("run");
    ok(&run("pretrain", &cfg, &["--out", out.to_str().unwrap()]));
    let log = read_log(&out.join(LOG)).unwrap();
    let ratio: Vec<f64> = log
        .iter()
        .filter_map(|r| r["contrast_ratio"].as_f64())
        .collect();
    let n = ratio.len();
    assert!(n >= 70, "{n} contrast iterations logged");
    assert!(log.iter().all(|r| r["task"] == "contrast"));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&ratio[..20]), mean(&ratio[n - 20..]));
    let told = ratio[n - 20..].iter().filter(|&&x| x > 0.0).count();
    eprintln!("contrast ratio {first:.3} → {last:.3}, last 20: {told} told apart");
    assert!(
        last >= first + 1.0,
        "log-likelihood ratio {first:.3} → {last:.3}"
    );
    assert!(told >= 16, "{told} of the last 20 draws told apart");
    assert!(out.join("plots/contrast_ratio.png").is_file());
    // one episode: no other path to compare with, refused before training
    let one = d.path().join("one");
    let o = run(
        "pretrain",
        &cfg,
        &["--out", one.to_str().unwrap(), "--episodes", "1"],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("train.pretrain.contrast") && err.contains("has none"),
        "{err}"
    );
    // the grounding probe on the same train rollouts: the trained policy tells its instructions
    // apart, the untrained one it started from barely
    let untrained = d.path().join("untrained.safetensors");
    ok(&stbooster()
        .arg("init-checkpoint")
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&untrained)
        .output()
        .unwrap());
    let probe_with = |ck: &Path, name: &str, other: &str| -> serde_json::Value {
        let rep = d.path().join(name);
        ok(&stbooster()
            .arg("probe-instruction")
            .arg("--config")
            .arg(&cfg)
            .arg("--data")
            .arg(small_data())
            .arg("--checkpoint")
            .arg(ck)
            .args([
                "--split", "train", "--other", other, "--log", "warn", "--out",
            ])
            .arg(&rep)
            .output()
            .unwrap());
        serde_json::from_str(&std::fs::read_to_string(rep).unwrap()).unwrap()
    };
    let probe = |ck: &Path, name: &str| probe_with(ck, name, "path");
    let before = probe(&untrained, "before.json");
    let after = probe(&out.join("model.safetensors"), "after.json");
    let r = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    eprintln!(
        "probe: ratio {:.3} → {:.3}, told apart {:.2} → {:.2}",
        r(&before, "mean_ratio"),
        r(&after, "mean_ratio"),
        r(&before, "told_apart"),
        r(&after, "told_apart")
    );
    assert_eq!(before["episodes"], after["episodes"]);
    assert!(before["episodes"].as_u64().unwrap() >= 4);
    assert!(r(&after, "mean_ratio") >= r(&before, "mean_ratio") + 1.0);
    assert!(r(&after, "told_apart") >= 0.8);
    assert!(r(&after, "agreement_own") > r(&after, "agreement_other"));
    // the own instruction against itself with left and right swapped: every rollout whose
    // instruction names a direction is compared with its own episode, and its decisions under
    // its own instruction are the path probe's, decision for decision
    let mirrored = probe_with(&out.join("model.safetensors"), "dirs.json", "directions");
    eprintln!(
        "probe, left and right swapped: {} rollouts ({} without a direction word), ratio {:.3}",
        mirrored["episodes"],
        mirrored["skipped"],
        r(&mirrored, "mean_ratio")
    );
    assert_eq!(mirrored["other"], "directions");
    let rows = |v: &serde_json::Value| v["per_episode"].as_array().unwrap().clone();
    let total =
        |v: &serde_json::Value| v["episodes"].as_u64().unwrap() + v["skipped"].as_u64().unwrap();
    assert_eq!(total(&mirrored), total(&after));
    assert!(mirrored["episodes"].as_u64().unwrap() >= 4, "{mirrored}");
    for m in rows(&mirrored) {
        assert_eq!(m["other"], m["episode_id"]);
        let p = rows(&after)
            .into_iter()
            .find(|p| p["episode_id"] == m["episode_id"])
            .expect("a path-probe row for every mirrored rollout");
        assert_eq!(m["agree_own"], p["agree_own"]);
        assert_eq!(m["decisions"], p["decisions"]);
    }
}

/// Goal-room prediction and landmark grounding (`train.pretrain.goal_room` / `landmark` with
/// `model.goal_room` / `model.landmark = true`) on the small set's train episodes: each head on
/// `G̃^f` learns its labels (the kind of room the episode ends in; the furniture the instruction
/// names), the checkpoint carries the heads and still loads into the model without them
/// (evaluation never reads them), the heads themselves train (a run training only them changes
/// them and nothing else), fine-tuning runs both tasks online, and a task without its head is
/// refused by name.
#[test]
fn goal_room_and_landmark_heads_learn_their_labels_and_train() {
    let d = tempfile::tempdir().unwrap();
    let train = r#"
[eval]
candidates = "oracle"

[train.pretrain]
iterations = 60
lr = 2e-3
warmup = 5
checkpoint_every = 60
mlm = 0.0
hsap = 1.0
gahp = 0.0
goal_room = 1.0
landmark = 1.0
train_text = false

[train.finetune]
iterations = 3
teacher_interval = 2
val_every = 0
checkpoint_every = 3
train_text = false
goal_room = 1.0
landmark = 1.0
"#;
    let cfg = tiny_config(d.path(), train);
    let out = d.path().join("run");
    ok(&run(
        "pretrain",
        &cfg,
        &[
            "--out",
            out.to_str().unwrap(),
            "--set",
            "model.goal_room=true",
            "--set",
            "model.landmark=true",
        ],
    ));
    let log = read_log(&out.join(LOG)).unwrap();
    let series = |key: &str| -> Vec<f64> { log.iter().filter_map(|r| r[key].as_f64()).collect() };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    for (task, bce_fall, acc_end) in [("goal_room", 0.6, 0.85), ("landmark", 0.7, 0.8)] {
        let bce = series(&format!("{task}_bce"));
        let acc = series(&format!("{task}_acc"));
        let n = bce.len();
        assert!(n >= 50, "{n} {task} iterations logged");
        let (first, last) = (mean(&bce[..10]), mean(&bce[n - 10..]));
        eprintln!(
            "{task} BCE {first:.3} → {last:.3}, accuracy {:.2} → {:.2}",
            mean(&acc[..10]),
            mean(&acc[n - 10..])
        );
        assert!(
            last <= bce_fall * first,
            "{task} BCE {first:.3} → {last:.3}"
        );
        assert!(mean(&acc[n - 10..]) >= acc_end, "{task} accuracy {acc:?}");
        assert!(out.join(format!("plots/{task}_acc.png")).is_file());
    }
    let w = weights(&out.join("model.safetensors"));
    assert!(w.iter().any(|(k, _)| k.starts_with("goal_room.")));
    assert!(w.iter().any(|(k, _)| k.starts_with("landmark.")));
    // a run from that model, with both heads
    let model = out.join("model.safetensors");
    let from_model = |cmd: &str, dir: &Path, extra: &[&str]| {
        let mut args = vec![
            "--out",
            dir.to_str().unwrap(),
            "--init",
            model.to_str().unwrap(),
            "--set",
            "model.goal_room=true",
            "--set",
            "model.landmark=true",
        ];
        args.extend_from_slice(extra);
        ok(&run(cmd, &cfg, &args));
    };
    // the heads are trainable variables: a run training only them moves them and nothing else
    let heads = d.path().join("heads");
    from_model(
        "pretrain",
        &heads,
        &[
            "--set",
            "train.pretrain.iterations=3",
            "--set",
            "train.pretrain.checkpoint_every=3",
            "--set",
            r#"train.pretrain.train_only=["goal_room.", "landmark."]"#,
        ],
    );
    let moved: Vec<String> = weights(&heads.join("model.safetensors"))
        .into_iter()
        .zip(&w)
        .filter(|((_, a), (_, b))| a != b)
        .map(|((k, _), _)| k)
        .collect();
    assert!(
        !moved.is_empty()
            && moved
                .iter()
                .all(|k| k.starts_with("goal_room.") || k.starts_with("landmark.")),
        "{moved:?}"
    );
    // fine-tuning runs both tasks at every online decision
    let ft = d.path().join("ft");
    from_model("finetune", &ft, &[]);
    let ft_log = read_log(&ft.join(LOG)).unwrap();
    assert_eq!(ft_log.len(), 3);
    for key in ["goal_room_bce", "landmark_bce"] {
        assert!(
            ft_log
                .iter()
                .any(|r| r[key].as_f64().is_some_and(|b| b > 0.0)),
            "{key} in {ft_log:?}"
        );
    }
    // the model without the head (the config as given) reads the checkpoint
    let rep = d.path().join("probe.json");
    ok(&run(
        "probe-instruction",
        &cfg,
        &[
            "--checkpoint",
            out.join("model.safetensors").to_str().unwrap(),
            "--split",
            "train",
            "--out",
            rep.to_str().unwrap(),
        ],
    ));
    // the task without its head
    let o = run(
        "pretrain",
        &cfg,
        &["--out", d.path().join("no-head").to_str().unwrap()],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("train.pretrain.goal_room") && err.contains("model.goal_room = true"),
        "{err}"
    );
    // refused before anything is written
    assert!(!d.path().join("no-head").exists());
    let o = run(
        "finetune",
        &cfg,
        &[
            "--out",
            d.path().join("no-head-ft").to_str().unwrap(),
            "--set",
            "model.goal_room=true",
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("train.finetune.landmark") && err.contains("model.landmark = true"),
        "{err}"
    );
    assert!(!d.path().join("no-head-ft").exists());
}

/// A rollout cut by the decision cap keeps the teacher's choice as the label of its last
/// decision (the agent is still made to stop there): only a decision within the teacher's stop
/// radius is labelled STOP.
#[test]
fn the_capped_rollouts_last_label_is_the_teachers_not_stop() {
    use stbooster::episode::CandidateSource;
    use stbooster::model::agent::Agent;
    use stbooster::train::rollout::{build_rollouts, FeatureCache, RolloutSpec};
    use stbooster_scenes::episodes::load_split;
    use stbooster_scenes::generate::episodes_dir;
    use stbooster_simbridge::{BridgeSimulator, Simulator};

    let cfg = stbooster::config::Config::load(&repo().join("configs/tiny.toml")).unwrap();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &candle_core::Device::Cpu).unwrap();
    let data = small_data();
    let d = tempfile::tempdir().unwrap();
    let cache = FeatureCache::new(d.path(), "k");
    let file = load_split(&episodes_dir(data), "train").unwrap();
    let eps: Vec<_> = file.episodes.iter().collect();
    let spec = RolloutSpec {
        split: "train",
        source: CandidateSource::Oracle,
        data,
        max_decisions: 2,
        max_actions: 500,
        teacher_stop_m: 1.5,
    };
    let mut sim = BridgeSimulator::new(&cfg.sim, data).unwrap();
    let rollouts = build_rollouts(&cache, &spec, &eps, &agent, &mut sim, |_| {}).unwrap();
    let mut far = 0;
    for (r, ep) in rollouts.iter().zip(&eps) {
        assert!(r.steps.len() <= 2);
        let last = r.steps.last().unwrap();
        sim.reset(ep).unwrap();
        let goal = ep.goals[0].position;
        let left = sim.geodesic_distance(last.position, goal).unwrap();
        if left >= 1.5 {
            far += 1;
            assert_eq!(
                r.steps.len(),
                2,
                "the teacher walks on while far from the goal"
            );
            assert!(
                last.teacher.is_some(),
                "{}: {left} m from the goal",
                r.episode_id
            );
        } else {
            assert!(last.teacher.is_none());
        }
    }
    assert!(far > 0, "no rollout was cut by the cap");
}

/// Pretraining with B rollouts per optimiser step and GAHP from the HSAP pass: each iteration is
/// one step over B draws, logged with their count and the GAHP term.
#[test]
fn pretraining_steps_on_batches_of_rollouts_with_gahp_from_the_hsap_pass() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "[train.pretrain]\niterations = 3\nbatch = 3\ngahp_with_hsap = 1.0\nmlm = 0.0\ngahp = 0.0\ntrain_text = false\n",
    );
    let out = d.path().join("pt");
    ok(&run("pretrain", &cfg, &["--out", out.to_str().unwrap()]));
    let log = read_log(&out.join(LOG)).unwrap();
    assert_eq!(log.len(), 3);
    for r in &log {
        assert_eq!(r["batch"].as_u64(), Some(3));
        assert_eq!(r["n_hsap"].as_u64(), Some(3));
        assert!(r["gahp_with_hsap"]
            .as_f64()
            .is_some_and(|g| g.is_finite() && g >= 0.0));
        assert!(r["loss"].as_f64().is_some_and(f64::is_finite));
    }
    // one rollout per step keeps the single task's record
    let cfg1 = tiny_config(
        d.path(),
        "[train.pretrain]\niterations = 2\nmlm = 0.0\ngahp = 0.0\ntrain_text = false\n",
    );
    let out1 = d.path().join("pt1");
    ok(&run("pretrain", &cfg1, &["--out", out1.to_str().unwrap()]));
    let log = read_log(&out1.join(LOG)).unwrap();
    assert!(log
        .iter()
        .all(|r| r["task"] == "hsap" && r.get("batch").is_none()));
}

/// Issue 17 item 6: `train.pretrain.batch_passes` runs each HSAP or GAHP rollout's passes as one
/// batch. With the transformer dropout off (its masks are drawn in another order) the runs are
/// the step-by-step ones to rounding: the same episodes and tasks, the same losses and teacher
/// agreement and gradient norms over four optimiser steps, the same weights and first moments
/// after them; feature dropout draws as before.
#[test]
fn batched_rollout_passes_train_as_the_step_by_step_ones() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "feat_dropout = 0.2\n[train.pretrain]\niterations = 4\nbatch = 2\nwarmup = 1\nlr = 1e-3\ngahp_with_hsap = 1.0\nmlm = 0.0\nhsap = 1.0\ngahp = 1.0\n",
    );
    let train = |batched: bool, dropout: f64| {
        let out = d.path().join(format!("pt-{batched}-{dropout}"));
        let set = format!("train.pretrain.batch_passes={batched}");
        let p = format!("model.dropout={dropout}");
        ok(&run(
            "pretrain",
            &cfg,
            &["--out", out.to_str().unwrap(), "--set", &p, "--set", &set],
        ));
        (read_log(&out.join(LOG)).unwrap(), out.join(CHECKPOINT))
    };
    let (log_a, ck_a) = train(false, 0.0);
    let (log_b, ck_b) = train(true, 0.0);
    assert_eq!(log_a.len(), 4);
    assert_eq!(log_a.len(), log_b.len());
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0);
    let mut gahp_seen = false;
    for (a, b) in log_a.iter().zip(&log_b) {
        for key in ["split", "episode", "task", "n_hsap", "n_gahp", "hsap_acc"] {
            assert_eq!(a.get(key), b.get(key), "{key}: {a} vs {b}");
        }
        for key in [
            "loss",
            "loss_hsap",
            "loss_gahp",
            "gahp_with_hsap",
            "grad_norm",
        ] {
            match (
                a.get(key).and_then(|v| v.as_f64()),
                b.get(key).and_then(|v| v.as_f64()),
            ) {
                (Some(x), Some(y)) => {
                    assert!(close(x, y), "{key}: {x} vs {y}");
                    gahp_seen |= key == "gahp_with_hsap";
                }
                (x, y) => assert_eq!(x, y, "{key}"),
            }
        }
    }
    assert!(gahp_seen, "GAHP from the HSAP pass was logged: {log_a:?}");
    // the weights and Adam's first moments, but for the noise of gradients zero in exact
    // arithmetic (an attention key's bias under the softmax); the batch's products round
    // otherwise than one pass's, more than another order of the same sums does
    same_up_to(&ck_a, &ck_b, 1e-5, 1e-3);
    // the switch is read: with the dropout on, its masks fall in another order
    let (on_a, _) = train(false, 0.1);
    let (on_b, _) = train(true, 0.1);
    let losses = |log: &[serde_json::Value]| -> Vec<f64> {
        log.iter().filter_map(|r| r["loss"].as_f64()).collect()
    };
    assert_ne!(losses(&on_a), losses(&on_b), "batch_passes changed nothing");
}

/// The room channel end to end: a pretraining run fits the view head on the rollouts' labelled
/// views before its first iteration (`room_head.json`), trains it by its own term (`room_ce` in
/// the log), and the checkpoint is read back by a command given the same switch; without it
/// the checkpoint is refused, naming the switch.
#[test]
fn the_room_channel_fits_its_head_trains_it_and_needs_its_switch_to_be_read() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "[train.pretrain]\niterations = 2\nbatch = 2\nmlm = 0.0\ngahp = 0.0\ntrain_text = false\nsemantic_rooms = 1.0\nsemantic_rooms_fit = 100\n",
    );
    let out = d.path().join("pt");
    let on = ["--set", "model.semantic_rooms=true"];
    let mut args = vec!["--out", out.to_str().unwrap()];
    args.extend(on);
    ok(&run("pretrain", &cfg, &args));
    let fit: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("room_head.json")).unwrap())
            .unwrap();
    assert!(fit["views"].as_u64().is_some_and(|v| v > 0), "{fit}");
    assert!(
        fit["accuracy"].as_f64().is_some_and(|a| a > 1.0 / 7.0),
        "the fitted head beats chance on its own views: {fit}"
    );
    let log = read_log(&out.join(LOG)).unwrap();
    assert!(
        log.iter().all(|r| r["room_ce"]
            .as_f64()
            .is_some_and(|c| c.is_finite() && c > 0.0)),
        "{log:?}"
    );
    let model = out.join("model.safetensors");
    let rep = d.path().join("probe.json");
    let mut args = vec![
        "--checkpoint",
        model.to_str().unwrap(),
        "--split",
        "train",
        "--episodes",
        "2",
        "--out",
        rep.to_str().unwrap(),
    ];
    let without = run("probe-instruction", &cfg, &args);
    assert!(!without.status.success());
    let err = String::from_utf8_lossy(&without.stderr);
    assert!(err.contains("semantic_rooms"), "{err}");
    args.extend(on);
    ok(&run("probe-instruction", &cfg, &args));
    // the term without the channel is refused
    let o = run(
        "pretrain",
        &cfg,
        &["--out", d.path().join("no-channel").to_str().unwrap()],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("model.semantic_rooms = true"), "{err}");
}

/// The feature cache is keyed by scene id and pose, and another data set reuses the ids for other
/// houses: pretraining on a set of another seed with the same cache is refused, naming the scene
/// and what to do (before, the other houses' cached features were read as these); a cached
/// rollout whose scene or instruction is not its episode's is recorded again, with a warning.
#[test]
fn a_feature_cache_of_another_data_set_is_refused_and_stale_rollouts_are_recorded_again() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(
        d.path(),
        "[eval]\ncandidates = \"oracle\"\n\n[train.pretrain]\niterations = 1\nmlm = 0.0\ngahp = 0.0\ntrain_text = false\n",
    );
    let a = d.path().join("a");
    ok(&run("pretrain", &cfg, &["--out", a.to_str().unwrap()]));
    // another seed: the same scene ids, other houses
    let other = d.path().join("other-data");
    stbooster_scenes::generate::generate(&other, &crate::common::small_options(12), &|_, _| {})
        .unwrap();
    let o = stbooster()
        .arg("pretrain")
        .arg("--config")
        .arg(&cfg)
        .arg("--data")
        .arg(&other)
        .args([
            "--out",
            d.path().join("b").to_str().unwrap(),
            "--log",
            "warn",
        ])
        .output()
        .unwrap();
    assert!(
        !o.status.success(),
        "another data set's cache must be refused"
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("was cached from other scene files") && err.contains("train.cache_dir"),
        "{err}"
    );
    // the same data with its cached rollouts' instructions changed: recorded again
    let rollouts: Vec<PathBuf> = walk(&d.path().join("cache"))
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "jsonl"))
        .collect();
    assert!(!rollouts.is_empty(), "the cache holds rollouts");
    let mut n = 0;
    for p in &rollouts {
        let text: String = std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["instruction"] = "stale".into();
                n += 1;
                format!("{v}\n")
            })
            .collect();
        std::fs::write(p, text).unwrap();
    }
    let c = d.path().join("c");
    let o = run("pretrain", &cfg, &["--out", c.to_str().unwrap()]);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("recorded again"), "{err}");
    let lines: usize = rollouts
        .iter()
        .map(|p| std::fs::read_to_string(p).unwrap().lines().count())
        .sum();
    assert_eq!(lines, 2 * n, "each stale rollout recorded once more");
}

/// `--ranks 2`, the step's rollouts split over two threads of one process: the same rollouts
/// and tasks as one rank, the loss within 1e-5, the weights as [`same_up_to_sum_order`] says;
/// stopped at 2 and resumed it equals the uninterrupted run bit for bit; and without
/// per-rollout streams it is refused, naming the setting.
#[test]
fn thread_ranks_train_the_weights_of_one_rank_and_resume_exactly() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), DATA_PARALLEL);
    let dir = |n: &str| d.path().join(n);
    let path = |n: &str| dir(n).to_str().unwrap().to_string();
    ok(&run("pretrain", &cfg, &["--out", &path("one")]));
    ok(&run(
        "pretrain",
        &cfg,
        &["--ranks", "2", "--out", &path("two")],
    ));
    let (l1, l2) = (
        read_log(&dir("one").join(LOG)).unwrap(),
        read_log(&dir("two").join(LOG)).unwrap(),
    );
    assert_eq!((l1.len(), l2.len()), (4, 4), "rank 0 alone writes the log");
    for (a, b) in l1.iter().zip(&l2) {
        for k in ["episode", "n_hsap", "batch", "iteration"] {
            assert_eq!(a[k], b[k], "{k}");
        }
        let (x, y) = (a["loss"].as_f64().unwrap(), b["loss"].as_f64().unwrap());
        assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "loss {x} vs {y}");
    }
    same_up_to_sum_order(&dir("one").join(CHECKPOINT), &dir("two").join(CHECKPOINT));
    ok(&run(
        "pretrain",
        &cfg,
        &["--ranks", "2", "--out", &path("cut"), "--stop-at", "2"],
    ));
    ok(&run(
        "pretrain",
        &cfg,
        &["--ranks", "2", "--resume", &path("cut")],
    ));
    assert_eq!(
        weights(&dir("cut").join(CHECKPOINT)),
        weights(&dir("two").join(CHECKPOINT)),
        "a resumed 2-rank run equals the uninterrupted one"
    );
    let o = run(
        "pretrain",
        &cfg,
        &[
            "--ranks",
            "2",
            "--out",
            &path("refused"),
            "--set",
            "train.pretrain.rollout_streams=false",
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("rollout_streams = true"), "{err}");
}
