//! Data-parallel pretraining over MPI (issue 20), run with a binary built with `--features mpi`
//! named by `STBOOSTER_MPI_BIN` (`./scripts/test` builds it, installs nothing, and sets it with
//! `STBOOSTER_REQUIRE_MPI=1`, so in CI these tests cannot skip): 2 ranks give 1 rank's weights
//! up to the order of the gradients' sums; a 2-rank run stopped and resumed equals an
//! uninterrupted one bit for bit; a rank that dies, or fails, ends the job without a hang and
//! the last checkpoint resumes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use stbooster::train::state::{read_log, read_meta, CHECKPOINT, LOG};

use stbooster_scenes::generate::{generate, GenerateOptions};

use crate::common::{
    same_up_to_sum_order, small_data, small_options, tiny_config, walk, weights,
    DATA_PARALLEL as TRAIN,
};

/// The MPI build, or `None` (a message says the tests skip) where it was not built.
fn mpi_bin() -> Option<PathBuf> {
    match std::env::var_os("STBOOSTER_MPI_BIN") {
        Some(p) => {
            let p = PathBuf::from(p);
            assert!(
                p.is_file(),
                "STBOOSTER_MPI_BIN={} is not a file",
                p.display()
            );
            Some(p)
        }
        None => {
            assert!(
                std::env::var_os("STBOOSTER_REQUIRE_MPI").is_none(),
                "STBOOSTER_REQUIRE_MPI is set but STBOOSTER_MPI_BIN is not"
            );
            eprintln!("skipped: STBOOSTER_MPI_BIN is not set (./scripts/test builds the MPI binary and sets it)");
            None
        }
    }
}

fn config(dir: &Path) -> PathBuf {
    tiny_config(dir, TRAIN)
}

/// `mpirun -np ranks BIN pretrain --config CFG --data DATA ARGS`, one thread a rank.
fn mpirun(bin: &Path, ranks: usize, cfg: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    mpirun_cmd(bin, "pretrain", ranks, cfg, small_data(), args, env)
}

/// `mpirun -np ranks BIN CMD --config CFG --data DATA ARGS`, one thread a rank.
fn mpirun_cmd(
    bin: &Path,
    cmd: &str,
    ranks: usize,
    cfg: &Path,
    data: &Path,
    args: &[&str],
    env: &[(&str, &str)],
) -> Output {
    let mut c = Command::new("mpirun");
    c.args([
        "-np",
        &ranks.to_string(),
        "--oversubscribe",
        "--bind-to",
        "none",
    ]);
    // OpenMPI refuses root without it (CI containers run as root)
    c.env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("RAYON_NUM_THREADS", "1");
    for (k, v) in env {
        c.env(k, v);
    }
    c.arg(bin)
        .arg(cmd)
        .arg("--config")
        .arg(cfg)
        .arg("--data")
        .arg(data)
        .args(args)
        .args(["--log", "warn"]);
    c.output().expect("mpirun (Debian: openmpi-bin)")
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// R = 2 against R = 1 with the same 4 rollouts a step, 4 AdamW steps at lr 1e-3: the same
/// rollouts and tasks (the log names them), losses within 1e-5, and every variable whose
/// gradient is above rounding within 1e-6 in its weights and 1e-4 in its first moments (the
/// sums differ in order only: 1 rank adds g0 + g1 + g2 + g3, 2 ranks (g0 + g2) + (g1 + g3));
/// rank 0 alone writes the run, and a 2-rank run stopped at 2 and resumed equals the
/// uninterrupted one bit for bit.
#[test]
fn two_ranks_train_the_weights_of_one_and_resume_exactly() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path());
    let (_, two) = one_against_two_ranks(
        &bin,
        "pretrain",
        &cfg,
        d.path(),
        4,
        &["episode", "n_hsap", "batch", "iteration"],
        &["hsap_acc"],
    );
    let cut = d.path().join("cut");
    assert_eq!(read_meta(&two.join(CHECKPOINT)).unwrap().iteration, 4);
    // stopped at 2, resumed with the same 2 ranks: the uninterrupted run, bit for bit
    ok(&mpirun(
        &bin,
        2,
        &cfg,
        &["--out", cut.to_str().unwrap(), "--stop-at", "2"],
        &[],
    ));
    assert_eq!(read_meta(&cut.join(CHECKPOINT)).unwrap().iteration, 2);
    ok(&mpirun(
        &bin,
        2,
        &cfg,
        &["--resume", cut.to_str().unwrap()],
        &[],
    ));
    assert_eq!(
        weights(&cut.join(CHECKPOINT)),
        weights(&two.join(CHECKPOINT)),
        "a resumed 2-rank run equals the uninterrupted one"
    );
    assert_eq!(read_log(&cut.join(LOG)).unwrap().len(), 4);
}

/// The feature cache built by 2 ranks at once (house h by rank h mod 2, each with its own
/// simulator, into its part file; rank 0 merges) is the one 1 rank builds: the same files, every
/// panorama's features and scene mark byte for byte, the same rollouts, no part file left.
#[test]
fn two_ranks_build_the_feature_cache_of_one() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path());
    // the small set with 3 train houses: rank 0 builds houses 0 and 2, rank 1 house 1
    let data = d.path().join("data");
    let opts = GenerateOptions {
        train_houses: 3,
        ..small_options(11)
    };
    generate(&data, &opts, &|_, _| {}).unwrap();
    let mut caches = vec![];
    for ranks in [1, 2] {
        let cache = d.path().join(format!("cache-{ranks}"));
        let out = d.path().join(format!("run-{ranks}"));
        let set = format!("train.cache_dir=\"{}\"", cache.display());
        ok(&mpirun_cmd(
            &bin,
            "pretrain",
            ranks,
            &cfg,
            &data,
            &[
                "--out",
                out.to_str().unwrap(),
                "--iterations",
                "1",
                "--set",
                &set,
            ],
            &[],
        ));
        caches.push(cache);
    }
    let files = |root: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = walk(root)
            .into_iter()
            .map(|p| p.strip_prefix(root).unwrap().to_path_buf())
            .collect();
        v.sort();
        v
    };
    let (a, b) = (files(&caches[0]), files(&caches[1]));
    assert_eq!(a, b, "the same files");
    let scenes = a
        .iter()
        .filter(|p| p.file_name().is_some_and(|n| n == "scene.fnv"))
        .count();
    assert_eq!(scenes, 3, "each rank builds some houses");
    let mut rollouts = 0;
    for f in &a {
        let (x, y) = (
            std::fs::read(caches[0].join(f)).unwrap(),
            std::fs::read(caches[1].join(f)).unwrap(),
        );
        if f.extension().is_some_and(|e| e == "jsonl") {
            assert!(!f.to_string_lossy().contains(".part"), "{f:?} left");
            // the same rollouts, in the order the ranks' parts were merged
            let by_id = |t: &[u8]| -> std::collections::BTreeMap<String, serde_json::Value> {
                String::from_utf8_lossy(t)
                    .lines()
                    .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
                    .map(|v| (v["episode_id"].as_str().unwrap().to_string(), v))
                    .collect()
            };
            let (m, n) = (by_id(&x), by_id(&y));
            assert_eq!(m, n, "{f:?}: the same rollouts");
            rollouts += m.len();
            // 1 rank wrote houses 0, 1, 2 in turn; the merge appends rank 0's part (houses 0
            // and 2), then rank 1's (house 1)
            let houses = |t: &[u8]| -> Vec<String> {
                let mut v: Vec<String> = vec![];
                for l in String::from_utf8_lossy(t).lines() {
                    let r: serde_json::Value = serde_json::from_str(l).unwrap();
                    let h = r["scene_id"].as_str().unwrap().to_string();
                    if v.last() != Some(&h) {
                        v.push(h);
                    }
                }
                v
            };
            let (one, two) = (houses(&x), houses(&y));
            assert_eq!(one.len(), 3, "{one:?}");
            assert_eq!(
                two,
                [one[0].clone(), one[2].clone(), one[1].clone()],
                "rank 1 recorded house 1"
            );
        } else {
            assert!(x == y, "{f:?} differs");
        }
    }
    assert!(rollouts >= 4, "{rollouts} rollouts");
}

/// `cmd` on 1 rank and on 2 into `dir/1` and `dir/2`, each run `steps` steps: the logs (rank 0
/// alone writes one) agree on `equal` exactly, on `close` within 1e-9 and on the loss within
/// 1e-5, and the checkpoints as [`same_up_to_sum_order`] says. Returns both run directories.
fn one_against_two_ranks(
    bin: &Path,
    cmd: &str,
    cfg: &Path,
    dir: &Path,
    steps: usize,
    equal: &[&str],
    close: &[&str],
) -> (PathBuf, PathBuf) {
    let (one, two) = (dir.join("1"), dir.join("2"));
    ok(&mpirun_cmd(
        bin,
        cmd,
        1,
        cfg,
        small_data(),
        &["--out", one.to_str().unwrap()],
        &[],
    ));
    ok(&mpirun_cmd(
        bin,
        cmd,
        2,
        cfg,
        small_data(),
        &["--out", two.to_str().unwrap()],
        &[],
    ));
    let (l1, l2) = (
        read_log(&one.join(LOG)).unwrap(),
        read_log(&two.join(LOG)).unwrap(),
    );
    assert_eq!(l1.len(), steps);
    assert_eq!(l2.len(), steps, "rank 0 alone writes the log");
    for (a, b) in l1.iter().zip(&l2) {
        for k in equal {
            assert_eq!(a[k], b[k], "{k}");
        }
        let num = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
        let (x, y) = (num(a, "loss"), num(b, "loss"));
        assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "loss {x} vs {y}");
        for k in close {
            let (x, y) = (num(a, k), num(b, k));
            assert!((x - y).abs() <= 1e-9, "{k} {x} vs {y}");
        }
    }
    same_up_to_sum_order(&one.join(CHECKPOINT), &two.join(CHECKPOINT));
    (one, two)
}

const FINETUNE: &str = r#"
[eval]
candidates = "oracle"

[train.finetune]
iterations = 3
lr = 1e-3
warmup = 1
teacher_interval = 2
checkpoint_every = 3
val_every = 0
batch = 2
rollout_streams = true
train_text = false
"#;

/// Fine-tuning online, 2 ranks against 1 with the same 2 episodes a step (each rank its own
/// simulator): the same episodes, decisions and teacher agreement in the log, the loss within
/// 1e-5, the weights as [`same_up_to_sum_order`] says.
#[test]
fn two_ranks_fine_tune_the_weights_of_one() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_config(d.path(), FINETUNE);
    one_against_two_ranks(
        &bin,
        "finetune",
        &cfg,
        d.path(),
        3,
        &[
            "episode",
            "decisions",
            "hsap_acc",
            "episode_success",
            "iteration",
        ],
        &[],
    );
}

/// `--ranks 2` (two threads of one process, the plain binary, no MPI) against `mpirun -np 2`:
/// the same log and the same checkpoint bit for bit, in pretraining and in fine-tuning (each
/// thread rank its own simulator): the same slots, and a sum of two that adds the same two
/// numbers.
#[test]
fn thread_ranks_train_and_fine_tune_the_bits_of_mpi_ranks() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    for (cmd, extra) in [("pretrain", TRAIN), ("finetune", FINETUNE)] {
        let dir = d.path().join(cmd);
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = tiny_config(&dir, extra);
        let (m, t) = (dir.join("mpi"), dir.join("threads"));
        ok(&mpirun_cmd(
            &bin,
            cmd,
            2,
            &cfg,
            small_data(),
            &["--out", m.to_str().unwrap()],
            &[],
        ));
        ok(&Command::new(env!("CARGO_BIN_EXE_stbooster"))
            .arg(cmd)
            .arg("--config")
            .arg(&cfg)
            .arg("--data")
            .arg(small_data())
            .args([
                "--ranks",
                "2",
                "--out",
                t.to_str().unwrap(),
                "--log",
                "warn",
            ])
            .output()
            .unwrap());
        let strip = |p: &Path| -> Vec<serde_json::Value> {
            read_log(&p.join(LOG))
                .unwrap()
                .into_iter()
                .map(|mut r| {
                    // the timings (forward_s, it_s, …)
                    r.as_object_mut().unwrap().retain(|k, _| !k.ends_with("_s"));
                    r
                })
                .collect()
        };
        assert_eq!(strip(&m), strip(&t), "{cmd}: the logs");
        assert_eq!(
            weights(&m.join(CHECKPOINT)),
            weights(&t.join(CHECKPOINT)),
            "{cmd}: thread ranks give the MPI ranks' checkpoint"
        );
    }
}

/// A rank killed (SIGKILL) at the fourth step's sums, and ranks whose loss is NaN in the fourth
/// step (after iteration 3, so iteration 2's checkpoint was written before step 3's sums):
/// each ends the whole job with an error within a minute (no hang in the other rank's sum),
/// the checkpoint of iteration 2 is intact, and the run resumes from it to the end.
#[test]
fn a_dead_or_failing_rank_ends_the_job_and_the_last_checkpoint_resumes() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path());
    for (name, env) in [
        ("killed", ("STBOOSTER_TEST_KILL_RANK", "1:3")),
        ("nan", ("STBOOSTER_TEST_NAN_AT", "3")),
    ] {
        let out = d.path().join(name);
        let t = Instant::now();
        let o = mpirun(&bin, 2, &cfg, &["--out", out.to_str().unwrap()], &[env]);
        assert!(!o.status.success(), "{name}: the job must fail");
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "{name}: the job took {:?} to end",
            t.elapsed()
        );
        let meta = read_meta(&out.join(CHECKPOINT)).unwrap();
        assert_eq!(
            meta.iteration, 2,
            "{name}: the last checkpoint is iteration 2's"
        );
        ok(&mpirun(
            &bin,
            2,
            &cfg,
            &["--resume", out.to_str().unwrap()],
            &[],
        ));
        assert_eq!(read_meta(&out.join(CHECKPOINT)).unwrap().iteration, 4);
    }
}

/// More than one rank without per-rollout streams is refused, naming the setting.
#[test]
fn two_ranks_need_per_rollout_streams() {
    let Some(bin) = mpi_bin() else { return };
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path());
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("rollout_streams = true", "rollout_streams = false");
    std::fs::write(&cfg, text).unwrap();
    let out = d.path().join("refused");
    let o = mpirun(&bin, 2, &cfg, &["--out", out.to_str().unwrap()], &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("train.pretrain.rollout_streams"), "{err}");
}
