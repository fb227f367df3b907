//! VLN-CE's episode metrics (SPEC §5), exactly as the benchmark defines them:
//! TL (path length), NE (geodesic distance from the end to the goal), OSR (some position within
//! the success distance, geodesically), SR (called STOP within it), SPL, nDTW and SDTW. Lengths
//! are metres; NE and OSR use the simulator's geodesic distance, never the Euclidean one.
//!
//! nDTW and SDTW follow VLN-CE's `NDTW` / `SDTW` measures (`habitat_extensions/measures.py`)
//! position for position: the measure records the agent's position after every action — not
//! at reset, so the start is in the sequence only when the first action left the agent there
//! (a turn) — and skips a position equal to the last one recorded (turns, blocked FORWARDs,
//! STOP); DTW is the exact one (VLN-CE's `dtw` with `FDTW` off) against the dense ground-truth
//! `locations`, normalised by their count × the success distance. [`ndtw_positions`] is that
//! sequence.

use serde::{Deserialize, Serialize};

/// VLN-CE's success distance.
pub const SUCCESS_DISTANCE_M: f64 = 3.0;

/// One episode's metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)] // the benchmark's names
pub struct EpisodeMetrics {
    pub TL: f64,
    pub NE: f64,
    pub OSR: f64,
    pub SR: f64,
    pub SPL: f64,
    pub nDTW: f64,
    pub SDTW: f64,
}

impl EpisodeMetrics {
    /// The mean of each metric over `all` (all 0 over none): summed in order from +0.0, then
    /// divided by the count (`sum` of nothing would be −0.0).
    pub fn mean(all: impl IntoIterator<Item = EpisodeMetrics>) -> EpisodeMetrics {
        let zero = EpisodeMetrics {
            TL: 0.0,
            NE: 0.0,
            OSR: 0.0,
            SR: 0.0,
            SPL: 0.0,
            nDTW: 0.0,
            SDTW: 0.0,
        };
        let (n, sum) = all.into_iter().fold((0usize, zero), |(n, a), m| {
            (
                n + 1,
                EpisodeMetrics {
                    TL: a.TL + m.TL,
                    NE: a.NE + m.NE,
                    OSR: a.OSR + m.OSR,
                    SR: a.SR + m.SR,
                    SPL: a.SPL + m.SPL,
                    nDTW: a.nDTW + m.nDTW,
                    SDTW: a.SDTW + m.SDTW,
                },
            )
        });
        let n = n.max(1) as f64;
        EpisodeMetrics {
            TL: sum.TL / n,
            NE: sum.NE / n,
            OSR: sum.OSR / n,
            SR: sum.SR / n,
            SPL: sum.SPL / n,
            nDTW: sum.nDTW / n,
            SDTW: sum.SDTW / n,
        }
    }
}

fn euclid(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Dynamic time warping with Euclidean point distances.
pub fn dtw(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    let m = b.len();
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut cur = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for p in a {
        cur[0] = f64::INFINITY;
        for (j, q) in b.iter().enumerate() {
            let best = prev[j].min(prev[j + 1]).min(cur[j]);
            cur[j + 1] = euclid(*p, *q) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[m]
}

/// The positions VLN-CE's NDTW measure feeds DTW, from `trajectory` (every low-level position,
/// the start first, then one per FORWARD / TURN): the positions after each action, each one
/// equal to the previous one skipped. An episode that stopped at once measures its start.
pub fn ndtw_positions(trajectory: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let after_actions = match trajectory {
        [_, rest @ ..] if !rest.is_empty() => rest,
        all => all,
    };
    let mut out: Vec<[f64; 3]> = Vec::with_capacity(after_actions.len());
    for p in after_actions {
        if out.last() != Some(p) {
            out.push(*p);
        }
    }
    out
}

/// The metrics of one episode.
///
/// `trajectory`: every low-level position, start included; `stopped`: the agent called STOP;
/// `reference`: the dense reference path (R2R-CE's ground-truth locations);
/// `start_to_goal_m`: the geodesic start–goal distance d₀; `geodesic(p)`: the simulator's geodesic
/// distance from `p` to the goal.
pub fn episode_metrics(
    trajectory: &[[f64; 3]],
    stopped: bool,
    reference: &[[f64; 3]],
    start_to_goal_m: f64,
    geodesic: &mut dyn FnMut([f64; 3]) -> f64,
) -> EpisodeMetrics {
    let tl: f64 = trajectory.windows(2).map(|w| euclid(w[0], w[1])).sum();
    let ne = trajectory.last().map_or(f64::INFINITY, |p| geodesic(*p));
    let osr = trajectory.iter().any(|p| geodesic(*p) < SUCCESS_DISTANCE_M);
    let sr = stopped && ne < SUCCESS_DISTANCE_M;
    let spl = if sr {
        start_to_goal_m / start_to_goal_m.max(tl).max(f64::MIN_POSITIVE)
    } else {
        0.0
    };
    let positions = ndtw_positions(trajectory);
    let ndtw = (-dtw(&positions, reference) / (reference.len() as f64 * SUCCESS_DISTANCE_M)).exp();
    let b = |x: bool| x as u8 as f64;
    EpisodeMetrics {
        TL: tl,
        NE: ne,
        OSR: b(osr),
        SR: b(sr),
        SPL: spl,
        nDTW: ndtw,
        SDTW: b(sr) * ndtw,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(from: f64, to: f64, step: f64) -> Vec<[f64; 3]> {
        let n = ((to - from).abs() / step).round() as usize;
        let s = if to >= from { step } else { -step };
        (0..=n).map(|i| [from + s * i as f64, 0.0, 0.0]).collect()
    }

    /// A straight corridor along x: the geodesic distance to the goal at x = 10 is |10 − x|.
    fn geo(p: [f64; 3]) -> f64 {
        (10.0 - p[0]).abs()
    }

    #[test]
    fn a_straight_path_to_the_goal() {
        let t = line(0.0, 10.0, 0.25);
        let m = episode_metrics(&t, true, &t, 10.0, &mut geo);
        assert!((m.TL - 10.0).abs() < 1e-9);
        assert_eq!((m.NE, m.SR, m.OSR), (0.0, 1.0, 1.0));
        assert!((m.SPL - 1.0).abs() < 1e-12);
        // VLN-CE records positions after actions: the first FORWARD's 0.25 stands for the
        // reference's start too (DTW 0.25 over 41 reference points)
        let expected = (-0.25f64 / (41.0 * 3.0)).exp();
        assert!(
            (m.nDTW - expected).abs() < 1e-12,
            "{} vs {expected}",
            m.nDTW
        );
        assert_eq!(m.SDTW, m.nDTW);
    }

    #[test]
    fn overshooting_and_coming_back() {
        // to x = 14 and back to x = 11: TL = 14 + 3 = 17, NE = 1
        let mut t = line(0.0, 14.0, 0.25);
        t.extend(line(14.0, 11.0, 0.25).into_iter().skip(1));
        let reference = line(0.0, 10.0, 0.25);
        let m = episode_metrics(&t, true, &reference, 10.0, &mut geo);
        assert!((m.TL - 17.0).abs() < 1e-9);
        assert!((m.NE - 1.0).abs() < 1e-12);
        assert_eq!(m.SR, 1.0);
        assert!((m.SPL - 10.0 / 17.0).abs() < 1e-12);
        // DTW by hand: the 28 points past x = 10 (10.25 … 14, then 13.75 … 11) all align with
        // the reference's last point: Σ |x − 10| = (0.25 + … + 4) + (3.75 + … + 1) = 34 + 28.5;
        // the reference's start aligns with the first recorded position, 0.25 away
        let expected = (-62.75f64 / (41.0 * 3.0)).exp();
        assert!((m.nDTW - expected).abs() < 1e-9, "{} vs {expected}", m.nDTW);
    }

    #[test]
    fn a_path_that_never_stops() {
        let t = line(0.0, 9.0, 0.25);
        let m = episode_metrics(&t, false, &line(0.0, 10.0, 0.25), 10.0, &mut geo);
        assert_eq!((m.SR, m.SPL, m.SDTW), (0.0, 0.0, 0.0));
        assert_eq!(m.OSR, 1.0, "it passed within 3 m");
        assert!((m.NE - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_reference_of_one_point_and_a_stop_far_away() {
        let t = line(0.0, 2.0, 0.5); // ends 8 m from the goal
        let m = episode_metrics(&t, true, &[[10.0, 0.0, 0.0]], 10.0, &mut geo);
        assert_eq!((m.SR, m.OSR), (0.0, 0.0));
        assert!((m.NE - 8.0).abs() < 1e-12);
        // DTW against one point: Σ distances of the positions after each action to it
        // = 9.5 + 9 + 8.5 + 8 = 35, |ref| = 1
        assert!((m.nDTW - (-35.0f64 / 3.0).exp()).abs() < 1e-15);
    }

    #[test]
    fn ne_and_osr_use_the_geodesic_not_the_euclidean_distance() {
        // the goal is 1 m away through a wall but 20 m around it
        let t = vec![[0.0, 0.0, 0.0]];
        let m = episode_metrics(&t, true, &t, 20.0, &mut |_p| 20.0);
        assert_eq!((m.NE, m.SR, m.OSR), (20.0, 0.0, 0.0));
    }

    /// Regression (issue 19): every low-level position went into DTW, the repeats of turns and
    /// blocked FORWARDs included. VLN-CE's NDTW (`habitat_extensions/measures.py`) records the
    /// position after each action and skips one equal to the last recorded. By hand, on
    /// x (metres): start 0; TURN 0, TURN 0, FORWARD 0.25, blocked FORWARD 0.25, FORWARD 0.5,
    /// TURN 0.5, FORWARD 0.75, STOP. VLN-CE records [0, 0.25, 0.5, 0.75]; against the
    /// reference [0, 0.5, 1] the DTW table
    ///   L\R     0     0.5   1
    ///   0       0     0.5   1.5
    ///   0.25    0.25  0.25  1.0
    ///   0.5     0.75  0.25  0.75
    ///   0.75    1.5   0.5   0.5
    /// gives DTW 0.5 and nDTW = exp(−0.5 / (3 · 3)) = exp(−1/18).
    #[test]
    fn ndtw_is_vln_ces_positions_after_actions_without_repeats() {
        let x = |v: f64| [v, 0.0, 0.0];
        let t: Vec<[f64; 3]> = [0.0, 0.0, 0.0, 0.25, 0.25, 0.5, 0.5, 0.75]
            .into_iter()
            .map(x)
            .collect();
        assert_eq!(ndtw_positions(&t), vec![x(0.0), x(0.25), x(0.5), x(0.75)]);
        let reference = [x(0.0), x(0.5), x(1.0)];
        assert!((dtw(&ndtw_positions(&t), &reference) - 0.5).abs() < 1e-12);
        let m = episode_metrics(&t, true, &reference, 1.0, &mut |p| (1.0 - p[0]).abs());
        let expected = (-1.0f64 / 18.0).exp(); // 0.9460
        assert!(
            (m.nDTW - expected).abs() < 1e-12,
            "{} vs {expected}",
            m.nDTW
        );
        assert!(
            (m.SDTW - expected).abs() < 1e-12,
            "stopped 0.25 m from the goal"
        );
        // every position, repeats and start included (the old measure), is another number
        let all = (-dtw(&t, &reference) / 9.0).exp();
        assert!((all - m.nDTW).abs() > 1e-3, "{all}");
        // a first FORWARD leaves the start out; an immediate STOP measures the start
        assert_eq!(ndtw_positions(&[x(0.0), x(0.25)]), vec![x(0.25)]);
        assert_eq!(ndtw_positions(&[x(0.0)]), vec![x(0.0)]);
    }
}
