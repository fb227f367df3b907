//! The Simulator over the real MuJoCo backend, through the real pyo3 bridge.

use stbooster_scenes::episodes::load_split;
use stbooster_scenes::generate::episodes_dir;
use stbooster_scenes::geometry::wrap_angle;
use stbooster_scenes::Action;
use stbooster_simbridge::{BridgeSimulator, Panorama, SimConfig, SimError, Simulator};

use crate::common::{default_data, room_data, room_episode, small_data, tiny, ROOM_HALF_M};

fn centre_depth(p: &Panorama, view: usize) -> f32 {
    let (_, h, w) = p.depth.dim();
    let (r, c) = (h / 2, w / 2);
    (p.depth[[view, r - 1, c - 1]]
        + p.depth[[view, r - 1, c]]
        + p.depth[[view, r, c - 1]]
        + p.depth[[view, r, c]])
        / 4.0
}

fn centre_rgb(p: &Panorama, view: usize) -> [u8; 3] {
    let (_, h, w, _) = p.rgb.dim();
    [0, 1, 2].map(|k| p.rgb[[view, h / 2, w / 2, k]])
}

#[test]
fn depth_at_view_centres_matches_the_walls_and_rgb_their_colours() {
    let data = room_data();
    let cfg = SimConfig {
        rgb_height: 64,
        rgb_width: 64,
        depth_height: 64,
        depth_width: 64,
        ..tiny()
    };
    let mut sim = BridgeSimulator::new(&cfg, data.path()).unwrap();
    sim.reset(&room_episode(0.0, 0.0, 0.0)).unwrap();
    let mut pano = Panorama::new(&cfg);
    let buffer = pano.rgb.as_ptr();
    sim.panorama(&mut pano).unwrap();
    assert_eq!(
        buffer,
        pano.rgb.as_ptr(),
        "the backend writes into the caller's buffer"
    );
    for view in 0..12 {
        // View i looks 30°·i counter-clockwise; the nearest wall's normal is at a multiple of 90°,
        // so the ray meets it at 0° or 30° off the normal: z-depth = half / cos(angle).
        let off = ((30 * view) % 90) as f64;
        let off = off.min(90.0 - off).to_radians();
        let expected = ROOM_HALF_M / off.cos();
        let got = centre_depth(&pano, view) as f64;
        assert!(
            (got - expected).abs() < 0.02,
            "view {view}: depth {got} vs {expected}"
        );
    }
    // ahead −z red, left −x green, behind +z blue, right +x yellow
    let [r, g, b] = centre_rgb(&pano, 0);
    assert!(r > 2 * g && r > 2 * b, "view 0 {:?}", [r, g, b]);
    let [r, g, b] = centre_rgb(&pano, 3);
    assert!(g > 2 * r && g > 2 * b, "view 3 {:?}", [r, g, b]);
    let [r, g, b] = centre_rgb(&pano, 6);
    assert!(b > 2 * r && b > 2 * g, "view 6 {:?}", [r, g, b]);
    let [r, g, b] = centre_rgb(&pano, 9);
    assert!(r > 2 * b && g > 2 * b, "view 9 {:?}", [r, g, b]);
}

#[test]
fn a_full_turn_returns_the_same_panorama() {
    let cfg = tiny();
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen").unwrap();
    let mut sim = BridgeSimulator::new(&cfg, data).unwrap();
    sim.reset(&eps.episodes[0]).unwrap();
    let mut a = Panorama::new(&cfg);
    sim.panorama(&mut a).unwrap();
    let start = sim.pose().unwrap();
    let turns = (360.0 / cfg.turn_angle_deg).round() as usize;
    for _ in 0..turns {
        let out = sim.step(Action::TurnLeft).unwrap();
        assert!(!out.collided);
    }
    let end = sim.pose().unwrap();
    assert!(wrap_angle(end.heading - start.heading).abs() < 1e-9);
    let mut b = Panorama::new(&cfg);
    sim.panorama(&mut b).unwrap();
    // the heading comes back to within 1e-9 rad, which can still move an edge that lies on a pixel
    // centre by one pixel: a few values may flip, the image must not
    let changed = a
        .rgb
        .iter()
        .zip(b.rgb.iter())
        .filter(|(x, y)| x.abs_diff(**y) > 1)
        .count();
    assert!(
        changed * 100 <= a.rgb.len(),
        "{changed} of {} rgb values differ after a full turn",
        a.rgb.len()
    );
    let dmax = a
        .depth
        .iter()
        .zip(b.depth.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(dmax < 1e-4, "depth differs by {dmax}");
}

#[test]
fn frames_round_trip_through_the_bridge() {
    let data = room_data();
    let mut sim = BridgeSimulator::new(&tiny(), data.path()).unwrap();
    sim.reset(&room_episode(0.0, 0.0, 0.0)).unwrap();
    for k in 0..24 {
        let heading = wrap_angle(k as f64 * 0.37 - 3.0);
        let x = -1.5 + 0.12 * k as f64;
        let z = 1.4 - 0.11 * k as f64;
        let pose = sim.reset(&room_episode(x, z, heading)).unwrap();
        assert!(
            (pose.position[0] - x).abs() < 1e-9 && (pose.position[2] - z).abs() < 1e-9,
            "{pose:?}"
        );
        assert!(pose.position[1].abs() < 1e-9);
        assert!(
            wrap_angle(pose.heading - heading).abs() < 1e-9,
            "{} vs {heading}",
            pose.heading
        );
        // a turn left is counter-clockwise: +15° in habitat's heading
        let out = sim.step(Action::TurnLeft).unwrap();
        assert!(wrap_angle(out.pose.heading - heading - 15f64.to_radians()).abs() < 1e-9);
        // forward moves along (−sin θ, −cos θ)
        let h = out.pose.heading;
        let f = sim.step(Action::Forward).unwrap();
        if !f.collided {
            let dx = f.pose.position[0] - out.pose.position[0];
            let dz = f.pose.position[2] - out.pose.position[2];
            assert!(
                (dx + 0.25 * h.sin()).abs() < 1e-6 && (dz + 0.25 * h.cos()).abs() < 1e-6,
                "{dx} {dz}"
            );
        }
    }
}

#[test]
fn forward_into_a_wall_stops_and_slides_along_it() {
    let data = room_data();
    let mut sim = BridgeSimulator::new(&tiny(), data.path()).unwrap();
    // straight at the −z wall: stops with the body outside the wall
    sim.reset(&room_episode(0.0, 0.0, 0.0)).unwrap();
    let mut collided = false;
    for _ in 0..16 {
        collided |= sim.step(Action::Forward).unwrap().collided;
    }
    let p = sim.pose().unwrap().position;
    assert!(collided);
    assert!(
        p[2] >= -ROOM_HALF_M + 0.1 - 1e-3,
        "went into the wall: z = {}",
        p[2]
    );
    assert!(
        p[2] < -ROOM_HALF_M + 0.1 + 0.01,
        "stopped short: z = {}",
        p[2]
    );
    assert!(p[0].abs() < 1e-6, "no sideways drift head-on: x = {}", p[0]);
    // at 30° to the wall's normal: it slides toward −x along the wall
    sim.reset(&room_episode(0.0, 0.0, 30f64.to_radians()))
        .unwrap();
    for _ in 0..8 {
        sim.step(Action::Forward).unwrap();
    }
    let before = sim.pose().unwrap().position;
    let out = sim.step(Action::Forward).unwrap();
    let after = out.pose.position;
    assert!(out.collided);
    assert!(after[2] >= -ROOM_HALF_M + 0.1 - 1e-3);
    assert!(
        before[0] - after[0] > 0.05,
        "no slide: x {} -> {}",
        before[0],
        after[0]
    );
}

#[test]
fn start_inside_a_wall_is_a_clear_error() {
    let data = room_data();
    let mut sim = BridgeSimulator::new(&tiny(), data.path()).unwrap();
    let err = sim.reset(&room_episode(0.0, -1.98, 0.0)).unwrap_err();
    assert!(matches!(err, SimError::InvalidStart { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("room-1") && msg.contains("-1.98") && msg.contains("not navigable"),
        "{msg}"
    );
}

#[test]
fn missing_scene_is_a_clear_error() {
    let data = room_data();
    let mut sim = BridgeSimulator::new(&tiny(), data.path()).unwrap();
    let mut ep = room_episode(0.0, 0.0, 0.0);
    ep.scene_id = "house_9999".into();
    let msg = sim.reset(&ep).unwrap_err().to_string();
    assert!(
        msg.contains("house_9999")
            && msg.contains("not found")
            && msg.contains("scenes/house_9999"),
        "{msg}"
    );
}

/// A scene file MuJoCo refuses is one line (file, line, MuJoCo's message; the traceback goes to
/// the debug log); any other Python exception carries its traceback.
#[test]
fn a_broken_scene_is_one_line_and_a_python_exception_carries_its_traceback() {
    let data = room_data();
    let scene = data.path().join("scenes").join("room");
    std::fs::write(
        scene.join("house.xml"),
        "<mujoco><worldbody><geom type=\"nonsense\"/></worldbody></mujoco>",
    )
    .unwrap();
    let mut sim = BridgeSimulator::new(&tiny(), data.path()).unwrap();
    let err = sim.reset(&room_episode(0.0, 0.0, 0.0)).unwrap_err();
    match &err {
        SimError::SceneLoad { scene_id, message } => {
            assert_eq!(scene_id, "room");
            let want = format!("{}: line 1: ", scene.join("house.xml").display());
            assert!(
                message.contains(&want)
                    && message.contains("invalid keyword: 'nonsense'")
                    && !message.contains('\n'),
                "{message}"
            );
        }
        other => panic!("expected a scene-load error, got {other}"),
    }
    let good = room_data();
    let mut sim = BridgeSimulator::new(&tiny(), good.path()).unwrap();
    sim.reset(&room_episode(0.0, 0.0, 0.0)).unwrap();
    let err = sim.topdown(0).unwrap_err(); // the backend refuses a width of 0 px
    match &err {
        SimError::Python {
            kind,
            traceback,
            message,
            ..
        } => {
            assert_eq!(kind, "ValueError", "{err}");
            assert!(message.contains("width_px"), "{message}");
            assert!(
                traceback.contains("Traceback") && traceback.contains("mujoco_backend.py"),
                "{traceback}"
            );
        }
        other => panic!("expected a Python error, got {other}"),
    }
}

#[test]
fn rendering_is_deterministic() {
    let cfg = tiny();
    let data = small_data();
    let eps = load_split(&episodes_dir(data), "val_unseen").unwrap();
    let render = || {
        let mut sim = BridgeSimulator::new(&cfg, data).unwrap();
        sim.reset(&eps.episodes[1]).unwrap();
        sim.step(Action::Forward).unwrap();
        let mut p = Panorama::new(&cfg);
        sim.panorama(&mut p).unwrap();
        p
    };
    let (a, b) = (render(), render());
    assert!(a.rgb.iter().any(|v| *v > 0));
    assert_eq!(a, b);
}

/// The shortest-path follower (Rust, on the grid) executed through MuJoCo reaches the goal of
/// every val_unseen episode of the default set.
#[test]
fn follower_reaches_every_default_val_unseen_goal() {
    let data = default_data();
    let file = load_split(&episodes_dir(&data), "val_unseen").unwrap();
    let mut sim = BridgeSimulator::new(&tiny(), &data).unwrap();
    let mut worst: f64 = 0.0;
    let mut failures = vec![];
    for ep in &file.episodes {
        sim.reset(ep).unwrap();
        let goal = ep.goals[0].position;
        let mut stopped = false;
        for _ in 0..500 {
            let a = sim.next_action(goal).unwrap();
            if a == Action::Stop {
                stopped = true;
                break;
            }
            sim.step(a).unwrap();
        }
        let pos = sim.pose().unwrap().position;
        let ne = sim.geodesic_distance(pos, goal).unwrap();
        worst = worst.max(ne);
        if !stopped || ne >= 3.0 {
            failures.push(format!(
                "episode {}: stopped {stopped}, distance to goal {ne:.2} m",
                ep.episode_id
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} failed:\n{}",
        failures.len(),
        file.episodes.len(),
        failures.join("\n")
    );
    eprintln!(
        "follower: {} episodes, worst final distance {worst:.3} m",
        file.episodes.len()
    );
}
