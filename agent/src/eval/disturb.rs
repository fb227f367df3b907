//! The robustness study's disturbances (paper §Performance, SPEC §6), each at a level in [0, 1]:
//! waypoint disturbance (that ratio of the candidate waypoints replaced by random ones), local
//! noise (motion blur and random rectangular masks on RGB and depth), and memory decay (that
//! ratio of the earlier visited nodes removed from the graph after each decision). All draw from
//! the episode's seeded generator, so a disturbed run is as reproducible as a clean one.

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use stbooster_simbridge::Panorama;

use super::EvalError;
use crate::model::topo_map::TopoMap;
use crate::model::waypoint::{Candidate, WaypointConfig};

/// `[disturb]` in a config; all 0 by default (no disturbance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct DisturbConfig {
    /// Ratio of candidate waypoints replaced by random ones.
    pub waypoint_ratio: f64,
    /// Local noise level: motion-blur length `level · 12` px and up to `level · 6` masks of up to
    /// `level · 30 %` of a view's side, per view.
    pub noise_level: f64,
    /// Ratio of the earlier visited nodes removed after each decision.
    pub memory_decay: f64,
}

impl DisturbConfig {
    pub fn is_clean(&self) -> bool {
        self.waypoint_ratio == 0.0 && self.noise_level == 0.0 && self.memory_decay == 0.0
    }

    /// Each level must lie in [0, 1] (the config check names the first that does not).
    pub fn check(&self) -> Result<(), EvalError> {
        for (key, value) in [
            ("waypoint_ratio", self.waypoint_ratio),
            ("noise_level", self.noise_level),
            ("memory_decay", self.memory_decay),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(EvalError::DisturbLevel {
                    key: key.to_string(),
                    value,
                });
            }
        }
        Ok(())
    }
}

/// Replaces `round(ratio · n)` of the candidates by random bins of the polar grid.
pub fn disturb_waypoints(
    cands: &mut [Candidate],
    ratio: f64,
    wp: &WaypointConfig,
    rng: &mut ChaCha8Rng,
) {
    let k = (ratio * cands.len() as f64).round() as usize;
    let mut idx: Vec<usize> = (0..cands.len()).collect();
    idx.shuffle(rng);
    for &i in idx.iter().take(k) {
        let a = rng.gen_range(0..wp.angle_bins);
        let d = rng.gen_range(0..wp.distance_bins);
        cands[i] = Candidate {
            angle_bin: a,
            distance_bin: d,
            angle_rad: wp.bin_angle_rad(a),
            distance_m: wp.bin_distance_m(d),
            score: cands[i].score,
        };
    }
}

/// Motion blur along the rows and random rectangular masks, on every view of RGB and depth.
pub fn local_noise(p: &mut Panorama, level: f64, rng: &mut ChaCha8Rng) {
    if level <= 0.0 {
        return;
    }
    let (v, h, w, _) = p.rgb.dim();
    let (_, dh, dw) = p.depth.dim();
    let blur = |len: usize, row: &mut [f32]| {
        if len <= 1 {
            return;
        }
        let src = row.to_vec();
        for (x, out) in row.iter_mut().enumerate() {
            let lo = x.saturating_sub(len / 2);
            let hi = (x + len - len / 2).min(src.len());
            *out = src[lo..hi].iter().sum::<f32>() / (hi - lo) as f32;
        }
    };
    for view in 0..v {
        let len = (level * 12.0 * w as f64 / 128.0).round() as usize;
        for y in 0..h {
            for c in 0..3 {
                let mut row: Vec<f32> = (0..w).map(|x| p.rgb[[view, y, x, c]] as f32).collect();
                blur(len, &mut row);
                for (x, val) in row.into_iter().enumerate() {
                    p.rgb[[view, y, x, c]] = val.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        let dlen = (level * 12.0 * dw as f64 / 128.0).round() as usize;
        for y in 0..dh {
            let mut row: Vec<f32> = (0..dw).map(|x| p.depth[[view, y, x]]).collect();
            blur(dlen, &mut row);
            for (x, val) in row.into_iter().enumerate() {
                p.depth[[view, y, x]] = val;
            }
        }
        let masks = rng.gen_range(0..=(level * 6.0).round() as usize);
        for _ in 0..masks {
            let (fw, fh) = (
                rng.gen_range(0.05..=0.05 + level * 0.25),
                rng.gen_range(0.05..=0.05 + level * 0.25),
            );
            let (fx, fy) = (rng.gen_range(0.0..1.0 - fw), rng.gen_range(0.0..1.0 - fh));
            for y in (fy * h as f64) as usize..((fy + fh) * h as f64) as usize {
                for x in (fx * w as f64) as usize..((fx + fw) * w as f64) as usize {
                    for c in 0..3 {
                        p.rgb[[view, y, x, c]] = 0;
                    }
                }
            }
            for y in (fy * dh as f64) as usize..((fy + fh) * dh as f64) as usize {
                for x in (fx * dw as f64) as usize..((fx + fw) * dw as f64) as usize {
                    p.depth[[view, y, x]] = 0.0;
                }
            }
        }
    }
}

/// Removes `round(ratio · k)` of the `k` earlier visited nodes (never the current one).
pub fn memory_decay(topo: &mut TopoMap, ratio: f64, rng: &mut ChaCha8Rng) -> usize {
    let cur = topo.current();
    let mut earlier: Vec<usize> = topo
        .visited()
        .into_iter()
        .filter(|&v| Some(v) != cur)
        .collect();
    let k = (ratio * earlier.len() as f64).round() as usize;
    earlier.shuffle(rng);
    earlier
        .iter()
        .take(k)
        .filter(|&&v| topo.remove_visited(v))
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use stbooster_simbridge::SimConfig;

    #[test]
    fn a_level_is_set_by_name_and_a_bad_key_or_level_is_named() {
        use crate::config::Config;
        let set = |kv: &str| Config::load_with(None, &[kv.to_string()]);
        let c = set("disturb.noise_level=0.3").unwrap();
        assert_eq!(c.disturb.noise_level, 0.3);
        assert_eq!(c.disturb.memory_decay, 0.0);
        let err = set("disturb.memory_decay=1.5").unwrap_err().to_string();
        assert!(
            err.contains("configs/cpu.toml with --set")
                && err.contains("disturb.memory_decay = 1.5: must be in [0, 1]"),
            "{err}"
        );
        let err = set("disturb.wind=0.1").unwrap_err().to_string();
        assert!(err.contains("wind") && err.contains("disturb"), "{err}");
    }

    #[test]
    fn waypoint_disturbance_replaces_that_ratio() {
        let wp = WaypointConfig::default();
        let base: Vec<Candidate> = (0..4)
            .map(|i| Candidate {
                angle_bin: 30 * i,
                distance_bin: 5,
                angle_rad: wp.bin_angle_rad(30 * i),
                distance_m: wp.bin_distance_m(5),
                score: 1.0,
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut c = base.clone();
        disturb_waypoints(&mut c, 0.5, &wp, &mut rng);
        assert_eq!(c.iter().zip(&base).filter(|(a, b)| a != b).count(), 2);
        let mut c0 = base.clone();
        disturb_waypoints(&mut c0, 0.0, &wp, &mut rng);
        assert_eq!(c0, base);
    }

    #[test]
    fn local_noise_blurs_masks_and_is_seeded() {
        let cfg = SimConfig {
            rgb_height: 32,
            rgb_width: 32,
            depth_height: 32,
            depth_width: 32,
            ..SimConfig::default()
        };
        let mut p = Panorama::new(&cfg);
        for ((_, _, x, _), v) in p.rgb.indexed_iter_mut() {
            *v = if x % 2 == 0 { 255 } else { 0 };
        }
        p.depth.fill(2.0);
        let (mut a, mut b) = (p.clone(), p.clone());
        local_noise(&mut a, 0.8, &mut ChaCha8Rng::seed_from_u64(4));
        local_noise(&mut b, 0.8, &mut ChaCha8Rng::seed_from_u64(4));
        assert_eq!(a, b);
        // stripes blurred toward grey, some depth masked to 0
        let grey = a.rgb.iter().filter(|&&v| v > 60 && v < 200).count();
        assert!(grey > a.rgb.len() / 3, "{grey}");
        assert!(a.depth.iter().any(|&d| d == 0.0));
        let mut c = p.clone();
        local_noise(&mut c, 0.0, &mut ChaCha8Rng::seed_from_u64(4));
        assert_eq!(c, p);
    }
}
