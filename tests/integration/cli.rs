//! The `stbooster` binary, as a user runs it.

use std::process::Command;

use stbooster_scenes::episodes::split_paths;
use stbooster_scenes::generate::episodes_dir;

use crate::common::{repo, small_data};

fn stbooster() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stbooster"))
}

#[test]
fn panorama_writes_views_depth_and_pictures() {
    let out = tempfile::tempdir().unwrap();
    let res = stbooster()
        .args([
            "panorama",
            "--split",
            "val_unseen",
            "--episode",
            "1",
            "--config",
        ])
        .arg(repo().join("configs/tiny.toml"))
        .arg("--data")
        .arg(small_data())
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    for i in 0..12 {
        let img = image::open(out.path().join(format!("rgb_{i:02}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (32, 32));
    }
    let pano = image::open(out.path().join("panorama.png")).unwrap();
    assert_eq!((pano.width(), pano.height()), (32 * 12, 64));
    assert!(out.path().join("topdown.png").is_file());
    let npy = std::fs::read(out.path().join("depth.npy")).unwrap();
    let hl = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let header = std::str::from_utf8(&npy[10..10 + hl]).unwrap();
    assert!(
        header.contains("'descr': '<f4'") && header.contains("(12, 32, 32)"),
        "{header}"
    );
    let depth: Vec<f32> = npy[10 + hl..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(depth.len(), 12 * 32 * 32);
    assert!(depth.iter().all(|d| (0.0..=10.0).contains(d)));
    assert!(
        depth.iter().any(|d| *d > 0.5),
        "depth is metric, not normalised"
    );
}

#[test]
fn a_malformed_episode_file_names_the_file_and_field() {
    let data = tempfile::tempdir().unwrap();
    let (p, _) = split_paths(&episodes_dir(data.path()), "val_unseen");
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    let (src, _) = split_paths(&episodes_dir(small_data()), "val_unseen");
    let file: serde_json::Value = stbooster_scenes::episodes::read_json(&src).unwrap();
    let mut broken = file.clone();
    broken["episodes"][1]["goals"] = serde_json::json!("nowhere");
    stbooster_scenes::episodes::write_json(&p, &broken).unwrap();
    let res = stbooster()
        .args([
            "panorama",
            "--split",
            "val_unseen",
            "--episode",
            "1",
            "--out",
            "/tmp/never",
        ])
        .arg("--data")
        .arg(data.path())
        .output()
        .unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("val_unseen.json.gz") && err.contains("episodes[1].goals"),
        "{err}"
    );
}

#[test]
fn validate_accepts_the_shipped_configs_and_names_unknown_keys() {
    let configs: Vec<_> = std::fs::read_dir(repo().join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    assert!(configs.len() >= 3);
    let res = stbooster().arg("validate").args(&configs).output().unwrap();
    assert!(
        res.status.success(),
        "{}{}",
        String::from_utf8_lossy(&res.stdout),
        String::from_utf8_lossy(&res.stderr)
    );

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(repo().join("configs/tiny.toml")).unwrap();
    std::fs::write(&bad, text.replace("hfov_deg", "hfov_degrees")).unwrap();
    let res = stbooster().arg("validate").arg(&bad).output().unwrap();
    assert!(!res.status.success());
    let out = String::from_utf8_lossy(&res.stdout);
    assert!(
        out.contains("bad.toml") && out.contains("hfov_degrees"),
        "{out}"
    );
}

#[test]
fn an_unknown_episode_id_is_named() {
    let res = stbooster()
        .args([
            "panorama",
            "--split",
            "val_unseen",
            "--episode",
            "99999",
            "--out",
            "/tmp/never",
        ])
        .arg("--data")
        .arg(small_data())
        .output()
        .unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("99999"), "{err}");
}
