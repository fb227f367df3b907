//! `stbooster eval` with the model-free agents: the loop, the controller, geodesics and the
//! teacher proven together; records, determinism, resume after a kill, errors per episode.

use std::path::Path;
use std::process::Command;

use stbooster::eval::record::{EpisodeRecord, Summary};

use crate::common::{default_data, small_data};

fn stbooster() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stbooster"))
}

/// `stbooster eval ARGS --data DATA --out OUT --log warn`, whatever its exit status.
fn try_eval(args: &[&str], data: &Path, out: &Path) -> std::process::Output {
    stbooster()
        .arg("eval")
        .args(args)
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .args(["--log", "warn"])
        .output()
        .unwrap()
}

/// [`try_eval`], which must succeed.
fn eval(args: &[&str], data: &Path, out: &Path) -> std::process::Output {
    let res = try_eval(args, data, out);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    res
}

/// `stbooster ARGS` (a checkpoint command), which must succeed.
fn succeed(args: &[&str]) {
    let res = stbooster().args(args).output().unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
}

fn summary(out: &Path) -> Summary {
    serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap()
}

fn records(out: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn teacher_shortest_path_and_random_on_the_default_val_unseen() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("teacher");
    eval(&["--agent", "teacher", "--candidates", "oracle"], &data, &t);
    let teacher = summary(&t);
    assert!(teacher.episodes >= 100);
    assert!(
        teacher.mean.SR >= 0.9,
        "teacher with oracle waypoints: SR {}",
        teacher.mean.SR
    );
    let s = dir.path().join("sp");
    eval(&["--agent", "shortest-path"], &data, &s);
    let sp = summary(&s);
    assert!(sp.mean.SR >= 0.95, "shortest-path: SR {}", sp.mean.SR);
    let r = dir.path().join("random");
    eval(&["--agent", "random", "--candidates", "oracle"], &data, &r);
    let random = summary(&r);
    assert!(
        random.mean.SR < 0.3 && random.mean.SR < teacher.mean.SR - 0.5,
        "random: SR {}",
        random.mean.SR
    );
    // records are complete
    for rec in records(&t) {
        assert!(rec.error.is_none());
        assert_eq!(
            rec.trajectory.len(),
            rec.actions.iter().filter(|a| **a != 0).count() + 1
        );
        assert!(rec.decisions.len() <= 15 && rec.actions.len() <= 500);
    }
}

#[test]
fn two_runs_give_identical_records() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    eval(
        &["--agent", "random", "--candidates", "oracle"],
        small_data(),
        &a,
    );
    eval(
        &["--agent", "random", "--candidates", "oracle"],
        small_data(),
        &b,
    );
    assert_eq!(
        std::fs::read(a.join("episodes.jsonl")).unwrap(),
        std::fs::read(b.join("episodes.jsonl")).unwrap()
    );
    assert_eq!(
        std::fs::read(a.join("metrics.json")).unwrap(),
        std::fs::read(b.join("metrics.json")).unwrap()
    );
}

#[test]
fn a_killed_run_resumes_to_the_same_files() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    let args = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "24",
    ];
    eval(&args, &data, &whole);
    // the same run, killed once a few episodes are on disk, then rerun
    let cut = dir.path().join("cut");
    let mut child = stbooster()
        .arg("eval")
        .args(args)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&cut)
        .args(["--log", "warn"])
        .spawn()
        .unwrap();
    let jsonl = cut.join("episodes.jsonl");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&jsonl)
        .map(|s| s.lines().count())
        .unwrap_or(0)
        < 3
        && t0.elapsed().as_secs() < 60
    {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let partial = std::fs::read_to_string(&jsonl).unwrap().lines().count();
    assert!(partial < 24, "the run finished before it could be killed");
    // a torn line, as a kill in the middle of a write leaves
    std::fs::OpenOptions::new()
        .append(true)
        .open(&jsonl)
        .map(|mut f| std::io::Write::write_all(&mut f, b"{\"episode_id\": \"1"))
        .unwrap()
        .unwrap();
    eval(&args, &data, &cut);
    assert_eq!(
        std::fs::read(whole.join("episodes.jsonl")).unwrap(),
        std::fs::read(&jsonl).unwrap()
    );
    assert_eq!(
        std::fs::read(whole.join("metrics.json")).unwrap(),
        std::fs::read(cut.join("metrics.json")).unwrap()
    );
}

/// Copies a directory tree.
fn copy_dir(from: &Path, to: &Path) {
    let mut stack = vec![(from.to_path_buf(), to.to_path_buf())];
    while let Some((f, t)) = stack.pop() {
        std::fs::create_dir_all(&t).unwrap();
        for e in std::fs::read_dir(&f).unwrap() {
            let p = e.unwrap().path();
            let q = t.join(p.file_name().unwrap());
            if p.is_dir() {
                stack.push((p, q));
            } else {
                std::fs::copy(&p, &q).unwrap();
            }
        }
    }
}

/// Regression (issue 19): a goal at x = 1e308 panicked in `NavGrid::snap` and killed the
/// evaluation, a reference-path point at −1e308 panicked while drawing its picture. Both are
/// now their episode's error, found at reset; the other episodes run and are drawn.
#[test]
fn positions_outside_the_scene_are_that_episodes_error_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    copy_dir(small_data(), &data);
    let (p, _) = stbooster_scenes::episodes::split_paths(
        &stbooster_scenes::generate::episodes_dir(&data),
        "val_unseen",
    );
    let mut file: serde_json::Value = stbooster_scenes::episodes::read_json(&p).unwrap();
    file["episodes"][1]["goals"][0]["position"][0] = serde_json::json!(1e308);
    file["episodes"][2]["reference_path"][1][2] = serde_json::json!(-1e308);
    stbooster_scenes::episodes::write_json(&p, &file).unwrap();
    let out = dir.path().join("out");
    let t = std::time::Instant::now();
    eval(
        &["--agent", "shortest-path", "--episodes", "4"],
        &data,
        &out,
    );
    assert!(t.elapsed().as_secs_f64() < 120.0, "{:?}", t.elapsed());
    let recs = records(&out);
    assert_eq!(recs.len(), 4);
    let err = recs[1].error.as_deref().unwrap();
    assert!(
        err.contains("goals[0].position") && err.contains("outside the scene"),
        "{err}"
    );
    let err = recs[2].error.as_deref().unwrap();
    assert!(
        err.contains("reference_path[1]") && err.contains("outside the scene"),
        "{err}"
    );
    assert!(recs[0].error.is_none() && recs[3].error.is_none());
    for r in &recs {
        assert!(out.join(format!("pictures/{}.png", r.episode_id)).is_file());
    }
}

/// Regression (issue 19): a run whose every episode failed exited 0 with `-0.0` metrics, an
/// empty split exited 0, and `--episodes 0` meant none for `eval` but all for `pretrain`.
#[test]
fn all_failed_and_empty_runs_exit_non_zero_and_episodes_0_means_all() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    copy_dir(small_data(), &data);
    let ep_dir = stbooster_scenes::generate::episodes_dir(&data);
    let (p, _) = stbooster_scenes::episodes::split_paths(&ep_dir, "val_unseen");
    let mut file: serde_json::Value = stbooster_scenes::episodes::read_json(&p).unwrap();
    let n = file["episodes"].as_array().unwrap().len();

    // --episodes 0: every episode of the split
    let all = dir.path().join("all");
    eval(
        &["--agent", "shortest-path", "--episodes", "0"],
        &data,
        &all,
    );
    assert_eq!(records(&all).len(), n);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(all.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["episodes_total"], n);
    assert_eq!(m["episodes_failed"], 0);
    assert_eq!(m["complete"], true);
    assert_eq!(m["ndtw_reference"], "gt_locations");

    // every episode fails: non-zero, with metrics.json saying so
    for ep in file["episodes"].as_array_mut().unwrap() {
        ep["scene_id"] = serde_json::json!("house_9999");
    }
    stbooster_scenes::episodes::write_json(&p, &file).unwrap();
    let out = dir.path().join("failed");
    let res = try_eval(
        &["--agent", "shortest-path", "--episodes", "2"],
        &data,
        &out,
    );
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success(), "{stderr}");
    assert!(
        stderr.contains("every one of the 2 episodes failed"),
        "{stderr}"
    );
    let s = summary(&out);
    assert_eq!((s.episodes, s.episodes_total, s.episodes_failed), (0, 2, 2));
    assert_eq!(s.mean.SR.to_string(), "0", "not -0");

    // an empty split: refused before anything runs
    let (empty, _) = stbooster_scenes::episodes::split_paths(&ep_dir, "empty");
    stbooster_scenes::episodes::write_json(&empty, &serde_json::json!({"episodes": []})).unwrap();
    let out = dir.path().join("empty");
    let res = try_eval(
        &["--agent", "shortest-path", "--split", "empty"],
        &data,
        &out,
    );
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(
        !res.status.success() && stderr.contains("has no episodes"),
        "{stderr}"
    );
    assert!(!out.join("metrics.json").exists());
}

/// Regression (issue 19): without `{split}_gt.json.gz` nDTW was measured against the sparse
/// `reference_path` with no word. Now a warning says so and metrics.json records it.
#[test]
fn a_missing_ground_truth_is_warned_about_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    copy_dir(small_data(), &data);
    let (_, gt) = stbooster_scenes::episodes::split_paths(
        &stbooster_scenes::generate::episodes_dir(&data),
        "val_unseen",
    );
    std::fs::remove_file(&gt).unwrap();
    let out = dir.path().join("out");
    let res = eval(
        &["--agent", "shortest-path", "--episodes", "2"],
        &data,
        &out,
    );
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(
        stderr.contains("sparse `reference_path`") && stderr.contains("is missing"),
        "{stderr}"
    );
    assert_eq!(summary(&out).ndtw_reference, "reference_path");
}

#[test]
fn a_missing_scene_is_that_episodes_error_not_a_crash() {
    let src = small_data();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // a copy of the small set whose second val_unseen episode names a scene that is not there
    copy_dir(src, &data);
    let (p, _) = stbooster_scenes::episodes::split_paths(
        &stbooster_scenes::generate::episodes_dir(&data),
        "val_unseen",
    );
    let mut file: serde_json::Value = stbooster_scenes::episodes::read_json(&p).unwrap();
    file["episodes"][1]["scene_id"] = serde_json::json!("house_9999");
    stbooster_scenes::episodes::write_json(&p, &file).unwrap();
    let out = dir.path().join("out");
    eval(
        &["--agent", "teacher", "--candidates", "oracle"],
        &data,
        &out,
    );
    let recs = records(&out);
    let n = file["episodes"].as_array().unwrap().len();
    assert_eq!(recs.len(), n);
    let err = recs[1].error.as_deref().unwrap();
    assert!(
        err.contains("house_9999") && err.contains("not found"),
        "{err}"
    );
    assert!(recs
        .iter()
        .enumerate()
        .all(|(i, r)| (i == 1) == r.error.is_some()));
    assert_eq!(summary(&out).episodes, n - 1);
}

/// Regression (issue 19): a broken `house.xml` put the whole Python traceback into the episode's
/// `error`, and a deleted one said "expected a scene directory" of a directory that exists.
/// Now: one line (file, line, MuJoCo's message) with the traceback in the debug log, and "house.xml
/// is missing from its directory".
#[test]
fn a_broken_or_deleted_house_xml_is_one_clear_line_in_the_episodes_error() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    copy_dir(small_data(), &data);
    let (p, _) = stbooster_scenes::episodes::split_paths(
        &stbooster_scenes::generate::episodes_dir(&data),
        "val_unseen",
    );
    let file: serde_json::Value = stbooster_scenes::episodes::read_json(&p).unwrap();
    let scene = file["episodes"][0]["scene_id"]
        .as_str()
        .unwrap()
        .to_string();
    let xml = stbooster_scenes::generate::scene_dir(&data, &scene).join("house.xml");
    let text = std::fs::read_to_string(&xml).unwrap();
    assert!(text.contains(r#"type="box""#));
    std::fs::write(&xml, text.replacen(r#"type="box""#, r#"type="boxx""#, 1)).unwrap();
    let on_scene = |recs: &[EpisodeRecord]| {
        assert!(
            recs.iter()
                .any(|r| r.scene_id != scene && r.error.is_none()),
            "the other scene's episodes run"
        );
        recs.iter()
            .filter(|r| r.scene_id == scene)
            .map(|r| r.error.clone().expect("this scene's episodes fail"))
            .collect::<Vec<String>>()
    };
    let args = ["--agent", "teacher", "--candidates", "oracle"];
    let out = dir.path().join("broken");
    let res = stbooster()
        .arg("eval")
        .args(args)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .env("RUST_LOG", "warn,stbooster_simbridge=debug")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "{stderr}");
    for err in on_scene(&records(&out)) {
        assert!(
            err.contains(&format!("{}: line ", xml.display()))
                && err.contains("invalid keyword: 'boxx'")
                && !err.contains('\n')
                && !err.contains("Traceback"),
            "{err}"
        );
    }
    assert!(
        stderr.contains("the backend could not load the scene") && stderr.contains("Traceback"),
        "the traceback is in the debug log: {stderr}"
    );
    std::fs::remove_file(&xml).unwrap();
    let out = dir.path().join("deleted");
    eval(&args, &data, &out);
    for err in on_scene(&records(&out)) {
        assert!(
            err.contains("house.xml is missing from its directory")
                && !err.contains("expected a scene directory"),
            "{err}"
        );
    }
}

/// habitat scenes (Matterport3D) have no viewpoint graph: `--candidates oracle` is refused
/// before anything starts (habitat-sim is not even imported), naming the file and the way out.
#[test]
fn oracle_candidates_on_habitat_scenes_without_viewpoints_fail_early() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // the small set's episodes, without its scenes
    copy_dir(
        &stbooster_scenes::generate::episodes_dir(small_data()),
        &stbooster_scenes::generate::episodes_dir(&data),
    );
    let config = crate::common::repo().join("configs/habitat.toml");
    let res = try_eval(
        &[
            "--config",
            config.to_str().unwrap(),
            "--agent",
            "teacher",
            "--candidates",
            "oracle",
        ],
        &data,
        &dir.path().join("out"),
    );
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success(), "{err}");
    assert!(
        err.contains("--candidates oracle reads each scene's viewpoint graph")
            && err.contains("viewpoints.json does not exist")
            && err.contains("use --candidates predictor"),
        "{err}"
    );
    assert!(!err.contains("habitat-sim >= 0.3.4"), "{err}");
}

/// `/proc/PID/stat` after the process's parenthesised name (`STATE PPID …`), if it exists.
#[cfg(target_os = "linux")]
fn proc_stat(pid: u32) -> Option<String> {
    let st = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    Some(st[st.rfind(')')? + 2..].to_string())
}

/// Workers die with the evaluation: SIGKILL the parent while a worker hangs on an episode, and
/// no worker is left running.
#[cfg(target_os = "linux")]
#[test]
fn workers_die_when_the_evaluation_is_killed() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let hung = dir.path().join("hung");
    let mut parent = std::process::Command::new(env!("CARGO_BIN_EXE_stbooster"))
        .args([
            "eval",
            "--agent",
            "teacher",
            "--candidates",
            "oracle",
            "--episodes",
            "4",
            "--workers",
            "2",
            "--episode-timeout-s",
            "600",
            "--log",
            "warn",
        ])
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("out"))
        .env("STBOOSTER_TEST_HANG_ONCE", format!("1:{}", hung.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let children = |pid: u32| -> Vec<u32> {
        std::fs::read_dir("/proc")
            .unwrap()
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .filter(|p| {
                // the ppid is the second field after the name
                proc_stat(*p).and_then(|st| st.split(' ').nth(1)?.parse::<u32>().ok()) == Some(pid)
            })
            .collect()
    };
    let t0 = std::time::Instant::now();
    while !hung.exists() {
        assert!(t0.elapsed().as_secs() < 120, "no worker reached episode 1");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let workers = children(parent.id());
    assert!(
        !workers.is_empty(),
        "the workers are the evaluation's children"
    );
    parent.kill().unwrap();
    parent.wait().unwrap();
    // gone, or a zombie (state Z) waiting for its reaper
    let alive = |p: &u32| proc_stat(*p).is_some_and(|st| !st.starts_with('Z'));
    let t0 = std::time::Instant::now();
    while workers.iter().any(alive) {
        assert!(
            t0.elapsed().as_secs() < 20,
            "workers {:?} outlived the evaluation",
            workers.iter().filter(|p| alive(p)).collect::<Vec<_>>()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

#[test]
fn workers_survive_a_sigkill_and_a_hang_and_match_a_single_process_run() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "16",
    ];
    let single = dir.path().join("single");
    eval(&args, &data, &single);
    // worker 1 is SIGKILLed on episode 3 and another hangs on episode 7: both are restarted
    // and the episodes retried; the files equal the single-process run's
    let par = dir.path().join("par");
    let res = stbooster()
        .arg("eval")
        .args(args)
        .args([
            "--workers",
            "2",
            "--episode-timeout-s",
            "5",
            "--log",
            "warn",
        ])
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&par)
        .env(
            "STBOOSTER_TEST_KILL_ONCE",
            format!("3:{}", dir.path().join("killed").display()),
        )
        .env(
            "STBOOSTER_TEST_HANG_ONCE",
            format!("7:{}", dir.path().join("hung").display()),
        )
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(
        dir.path().join("killed").exists() && dir.path().join("hung").exists(),
        "the faults were injected"
    );
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("restarting the worker"), "{err}");
    assert_eq!(
        std::fs::read(single.join("episodes.jsonl")).unwrap(),
        std::fs::read(par.join("episodes.jsonl")).unwrap()
    );
    assert_eq!(
        std::fs::read(single.join("metrics.json")).unwrap(),
        std::fs::read(par.join("metrics.json")).unwrap()
    );
}

/// A backend that prints on stdout when it loads a scene (MuJoCo with `SIMBRIDGE_TEST_STDOUT`,
/// from Python and straight onto fd 1, as habitat-sim's Magnum does) cannot reach the workers'
/// protocol: the records equal a single-process run's and the text ends up on stderr.
#[test]
fn a_backend_printing_on_stdout_does_not_break_the_workers() {
    let data = small_data();
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "4",
    ];
    let run = |name: &str, workers: &str| {
        let out = dir.path().join(name);
        let res = stbooster()
            .arg("eval")
            .args(args)
            .args(["--workers", workers, "--log", "warn"])
            .arg("--data")
            .arg(data)
            .arg("--out")
            .arg(&out)
            .env("SIMBRIDGE_TEST_STDOUT", "1")
            // this checkout's simbridge (the virtualenv's editable install may be another's)
            .env("PYTHONPATH", crate::common::repo().join("simbridge/python"))
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
        (out, res)
    };
    let (single, _) = run("single", "0");
    let (par, res) = run("par", "2");
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("Renderer: simbridge") && err.contains("OpenGL version: simbridge"),
        "the workers' backends printed, onto stderr: {err}"
    );
    assert!(!err.contains("restarting the worker"), "{err}");
    let recs = records(&par);
    assert_eq!(recs.len(), 4);
    assert!(recs.iter().all(|r| r.error.is_none()), "{recs:?}");
    assert_eq!(
        std::fs::read(single.join("episodes.jsonl")).unwrap(),
        std::fs::read(par.join("episodes.jsonl")).unwrap()
    );
    assert_eq!(
        std::fs::read(single.join("metrics.json")).unwrap(),
        std::fs::read(par.join("metrics.json")).unwrap()
    );
}

#[test]
fn disturbances_degrade_the_teacher_and_a_sweep_writes_its_rows_and_plot() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    eval(
        &[
            "--agent",
            "teacher",
            "--candidates",
            "oracle",
            "--episodes",
            "20",
            "--sweep",
            "disturb.waypoint_ratio=0,1",
        ],
        &data,
        &out,
    );
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(rows.len(), 2);
    let sr = |i: usize| rows[i]["summary"]["SR"].as_f64().unwrap();
    assert!(
        sr(0) >= 0.9 && sr(1) < sr(0) - 0.2,
        "clean {} vs all waypoints random {}",
        sr(0),
        sr(1)
    );
    assert!(image::open(out.join("sweep.png")).is_ok());
    // a bad key is named
    let args = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "1",
        "--set",
        "disturb.wind=0.3",
    ];
    let res = try_eval(&args, &data, &dir.path().join("bad"));
    assert!(!res.status.success());
    assert!(String::from_utf8_lossy(&res.stderr).contains("disturb.wind"));
}

#[test]
fn resuming_into_a_directory_of_another_run_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let teacher = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "2",
    ];
    eval(&teacher, small_data(), &out);
    let res = try_eval(
        &[
            "--agent",
            "random",
            "--candidates",
            "oracle",
            "--episodes",
            "2",
        ],
        small_data(),
        &out,
    );
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("another `agent`") && err.contains("teacher"),
        "{err}"
    );
    // the same run resumes, and removes what a killed write left (a process that is gone)
    let stale = [
        out.join(".metrics.json.tmp99999999"),
        out.join("pictures").join(".1.png.tmp99999999"),
    ];
    for p in &stale {
        std::fs::write(p, b"half").unwrap();
    }
    eval(&teacher, small_data(), &out);
    for p in &stale {
        assert!(!p.exists(), "{}", p.display());
    }
}

#[test]
fn the_stbooster_agent_runs_the_whole_loop_deterministically() {
    let repo = crate::common::repo();
    let dir = tempfile::tempdir().unwrap();
    let cfg = repo.join("configs/tiny.toml");
    let cfg = cfg.to_str().unwrap();
    let ck = dir.path().join("tiny.safetensors");
    let ckp = ck.to_str().unwrap();
    succeed(&["init-checkpoint", "--config", cfg, "--out", ckp]);
    let args = [
        "--config",
        cfg,
        "--checkpoint",
        ckp,
        "--agent",
        "stbooster",
        "--episodes",
        "2",
    ];
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    eval(&args, small_data(), &a);
    eval(&args, small_data(), &b);
    assert_eq!(
        std::fs::read(a.join("episodes.jsonl")).unwrap(),
        std::fs::read(b.join("episodes.jsonl")).unwrap()
    );
    // the GAH-weight analysis sets the model's δ (no weight depends on it, so the checkpoint
    // still loads), and the run records it
    let c = dir.path().join("c");
    let mut with_delta = args.to_vec();
    with_delta.extend(["--set", "model.gah.delta=0.5", "--gah", "on"]);
    with_delta[7] = "1";
    eval(&with_delta, small_data(), &c);
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["config"]["model"]["gah"]["delta"], 0.5, "{run}");
    assert!(run["config"]["eval"].get("gah_delta").is_none(), "{run}");
    // other weights at the same path (here the F16 export): a rerun into `a` is refused, not
    // resumed with the old weights' episodes
    let f16 = dir.path().join("tiny-f16.safetensors");
    let f16p = f16.to_str().unwrap();
    succeed(&[
        "export-checkpoint",
        "--config",
        cfg,
        "--from",
        ckp,
        "--out",
        f16p,
    ]);
    std::fs::rename(&f16, &ck).unwrap();
    let res = try_eval(&args, small_data(), &a);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        !res.status.success() && err.contains("`checkpoint_fnv`"),
        "{err}"
    );
    let recs = records(&a);
    assert_eq!(recs.len(), 2);
    for r in &recs {
        assert!(r.error.is_none(), "{:?}", r.error);
        assert!(!r.decisions.is_empty() && r.decisions.len() <= 15);
        let d = &r.decisions[0];
        assert!(d.gamma.is_some() && d.stop_prob.is_some() && d.experts_agree.is_some());
        assert_eq!(
            d.gah.as_ref().map(Vec::len),
            Some(55 * 55),
            "the GAH is used at evaluation"
        );
        assert!(!d.candidates.is_empty());
    }
    assert!(a.join("report.md").is_file());
    assert!(a
        .join("pictures")
        .join(format!("{}.png", recs[0].episode_id))
        .is_file());
}

/// The shipped checkpoint: its waypoint predictor gives the teacher a high SR, and the agent
/// itself navigates unseen houses far above the random agent (docs/RESULTS.md has the full
/// numbers). The first 32 val_unseen episodes, with the expert and GAH switches exercised.
#[test]
fn the_shipped_checkpoint_navigates_and_its_predictor_serves_the_teacher() {
    let data = default_data();
    let ck = crate::common::repo().join("checkpoints/cpu.safetensors");
    let ckp = ck.to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("teacher");
    eval(
        &[
            "--agent",
            "teacher",
            "--candidates",
            "predictor",
            "--checkpoint",
            ckp,
            "--episodes",
            "16",
        ],
        &data,
        &t,
    );
    let teacher = summary(&t);
    assert!(
        teacher.mean.SR >= 0.8,
        "teacher with predicted waypoints: SR {}",
        teacher.mean.SR
    );
    let a = dir.path().join("agent");
    eval(&["--episodes", "32"], &data, &a);
    let agent = summary(&a);
    assert!(
        agent.mean.SR >= SHIPPED_MIN_SR,
        "the shipped checkpoint on 32 val_unseen episodes: SR {}",
        agent.mean.SR
    );
    let g = dir.path().join("grid");
    eval(
        &["--episodes", "2", "--expert", "grid", "--gah", "noise"],
        &data,
        &g,
    );
    let md = std::fs::read_to_string(g.join("report.md")).unwrap();
    let row = md
        .lines()
        .skip_while(|l| !l.starts_with("| LSR (%)"))
        .nth(2)
        .unwrap_or_default();
    assert!(
        ["| 0.0 |", "| 50.0 |", "| 100.0 |"]
            .iter()
            .any(|p| row.starts_with(p)),
        "a grid-expert run reports its LSR: {row}"
    );
}

/// What the shipped checkpoint must reach on the first 32 val_unseen episodes: it succeeds on 26
/// of them (81.2%; 65.9% on all 129, random 3.9%: docs/RESULTS.md). The run is deterministic on
/// one machine; the bar sits one episode lower (25 of 32) because a CPU with other SIMD kernels
/// may round differently and flip a decision. A checkpoint or a change that navigates worse fails.
const SHIPPED_MIN_SR: f64 = 0.78;

/// The language ablation: `--instruction empty` gives the agent no words, `--instruction other`
/// the instruction of the episode half the split away, in a worker process as in this one;
/// each record keeps the instruction the agent was given.
#[test]
fn the_language_ablation_gives_no_or_another_episodes_instruction() {
    use stbooster_scenes::episodes::load_split;
    use stbooster_scenes::generate::episodes_dir;
    let split = load_split(&episodes_dir(small_data()), "val_unseen").unwrap();
    let n = split.episodes.len();
    assert!(n >= 2);
    let dir = tempfile::tempdir().unwrap();
    let base = ["--agent", "random", "--candidates", "oracle"];
    let other = dir.path().join("other");
    eval(
        &[&base[..], &["--instruction", "other", "--workers", "1"]].concat(),
        small_data(),
        &other,
    );
    let recs = records(&other);
    assert_eq!(recs.len(), n);
    for (i, r) in recs.iter().enumerate() {
        let own = &split.episodes[i].instruction.instruction_text;
        let swapped = &split.episodes[(i + n / 2) % n].instruction.instruction_text;
        assert_eq!(&r.instruction, swapped, "episode {}", r.episode_id);
        assert_ne!(&r.instruction, own, "episode {}", r.episode_id);
    }
    let empty = dir.path().join("empty");
    eval(
        &[&base[..], &["--instruction", "empty"]].concat(),
        small_data(),
        &empty,
    );
    assert!(records(&empty).iter().all(|r| r.instruction.is_empty()));
}

/// The episode driver over a recording: ST-Booster run on the real bridge through a
/// [`Recorder`], then on a [`FakeSimulator`] replaying what was recorded, gives the same records
/// bit for bit (the replay is what the agent's Python-free unit tests stand on).
#[test]
fn a_recorded_stbooster_run_replays_bit_for_bit_without_the_bridge() {
    use stbooster::eval::run::{AgentKind, EvalConfig, Runner};
    use stbooster::model::agent::Agent;
    use stbooster_scenes::episodes::load_split;
    use stbooster_scenes::generate::episodes_dir;
    use stbooster_simbridge::{BridgeSimulator, FakeSimulator, Recorder};

    let cfg =
        stbooster::config::Config::load(&crate::common::repo().join("configs/tiny.toml")).unwrap();
    let agent = Agent::new(&cfg.model, &cfg.encoders, &candle_core::Device::Cpu).unwrap();
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen")
        .unwrap()
        .episodes;
    let eps = &eps[..2];
    // ST-Booster (untrained: it may stop early) on the predictor's and on oracle candidates,
    // which render every decision's panorama, and the teacher on oracle candidates, which walks
    use stbooster::episode::CandidateSource::{Oracle, Predictor};
    let (mut panoramas, mut steps) = (0, 0);
    for (kind, candidates) in [
        (AgentKind::Stbooster, Predictor),
        (AgentKind::Stbooster, Oracle),
        (AgentKind::Teacher, Oracle),
    ] {
        let sim = Recorder::new(BridgeSimulator::new(&cfg.sim, data).unwrap());
        let ecfg = EvalConfig {
            candidates,
            ..EvalConfig::default()
        };
        let mut live = Runner::new(sim, Some(&agent), kind, ecfg.clone(), data).unwrap();
        let want: Vec<_> = eps.iter().map(|e| live.run_episode(e, &[])).collect();
        let recording = live.sim_mut().recording.clone();
        panoramas += recording.panoramas();
        steps += recording.steps();
        let fake = FakeSimulator::new(&cfg.sim, data, recording).unwrap();
        let mut replay = Runner::new(fake, Some(&agent), kind, ecfg, data).unwrap();
        let got: Vec<_> = eps.iter().map(|e| replay.run_episode(e, &[])).collect();
        for r in &want {
            assert!(r.error.is_none(), "{:?}", r.error);
            assert!(!r.decisions.is_empty());
        }
        assert_eq!(got, want, "{kind:?} on {candidates:?} candidates");
    }
    assert!(
        panoramas > 0 && steps > 0,
        "{panoramas} panoramas, {steps} steps"
    );
}

/// SIGTERM (what schedulers and `kill` send) stops a run as Ctrl-C does (issue 19): the episodes
/// in flight finish, `metrics.json` says the run is incomplete, and the process exits with an
/// error status of its own instead of dying on the signal.
#[test]
fn sigterm_stops_a_run_like_ctrl_c_and_marks_it_incomplete() {
    let data = default_data();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("term");
    let mut child = stbooster()
        .arg("eval")
        .args(["--agent", "teacher", "--candidates", "oracle"])
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .args(["--log", "warn"])
        .spawn()
        .unwrap();
    let jsonl = out.join("episodes.jsonl");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&jsonl)
        .map(|s| s.lines().count())
        .unwrap_or(0)
        < 3
        && t0.elapsed().as_secs() < 60
    {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let status = child.wait().unwrap();
    let done = std::fs::read_to_string(&jsonl).unwrap().lines().count();
    assert!(done < 129, "the run finished before the signal");
    assert!(
        status.code().is_some_and(|c| c != 0),
        "SIGTERM must end the run with an error status of its own, got {status:?}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["complete"], serde_json::json!(false), "{m}");
}

/// `eval --shard` and `merge`: two shards, one told its index by a Slurm job array's variables
/// and one by a Kubernetes Indexed Job's, merge into the unsharded run's files byte for byte;
/// shards of another run, a shard given twice and a missing shard are refused by name.
#[test]
fn two_shards_merged_equal_the_unsharded_run() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "--agent",
        "teacher",
        "--candidates",
        "oracle",
        "--episodes",
        "6",
    ];
    let full = dir.path().join("full");
    eval(&args, small_data(), &full);
    let shard = |env: &[(&str, &str)], spec: &str, out: &Path| {
        let mut c = stbooster();
        for k in [
            "SLURM_ARRAY_TASK_ID",
            "SLURM_ARRAY_TASK_MIN",
            "SLURM_ARRAY_TASK_COUNT",
            "JOB_COMPLETION_INDEX",
        ] {
            c.env_remove(k);
        }
        for (k, v) in env {
            c.env(k, v);
        }
        let res = c
            .arg("eval")
            .args(args)
            .args(["--shard", spec, "--data"])
            .arg(small_data())
            .arg("--out")
            .arg(out)
            .args(["--log", "warn"])
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
    };
    let (s0, s1) = (dir.path().join("s0"), dir.path().join("s1"));
    shard(&[("JOB_COMPLETION_INDEX", "0")], "2", &s0);
    shard(
        &[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
        "auto",
        &s1,
    );
    let (n0, n1) = (records(&s0).len(), records(&s1).len());
    assert_eq!((n0, n1), (3, 3));
    let merged = dir.path().join("merged");
    let merge = |dirs: &[&Path]| {
        stbooster()
            .arg("merge")
            .arg(&merged)
            .args(dirs)
            .output()
            .unwrap()
    };
    let res = merge(&[&s1, &s0]);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    for f in ["run.json", "episodes.jsonl", "metrics.json", "report.md"] {
        assert_eq!(
            std::fs::read(full.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f}"
        );
    }
    let pictures = |d: &Path| {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(d.join("pictures"))
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    };
    assert_eq!(pictures(&full), pictures(&merged));
    // the merged directory is the unsharded run: eval into it finds every episode done
    eval(&args, small_data(), &merged);
    assert_eq!(
        std::fs::read(full.join("episodes.jsonl")).unwrap(),
        std::fs::read(merged.join("episodes.jsonl")).unwrap()
    );
    let fails = |dirs: &[&Path], says: &str| {
        let res = merge(dirs);
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success() && err.contains(says), "{says}: {err}");
    };
    fails(&[&s0], "shard 1/2 is missing");
    fails(&[&s0, &s0], "are both shard 0/2");
    fails(&[&s0, &full], "was not made with --shard");
    let other = dir.path().join("other");
    let mut seeded = args.to_vec();
    seeded.extend(["--seed", "5", "--shard", "1/2"]);
    eval(&seeded, small_data(), &other);
    fails(&[&s0, &other], "are shards of different runs");
    // a shard that was stopped before its last episode
    let lines = std::fs::read_to_string(s1.join("episodes.jsonl")).unwrap();
    let cut: String = lines.lines().take(2).map(|l| format!("{l}\n")).collect();
    std::fs::write(s1.join("episodes.jsonl"), cut).unwrap();
    fails(&[&s0, &s1], "is partial: 1 of its episodes have no record");
}
