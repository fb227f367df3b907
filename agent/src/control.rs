//! The low-level controller (ETPNav; SPEC §3 "Control"): to reach a chosen ghost, walk the
//! graph's shortest path through visited nodes, then turn toward the ghost (rounded to the
//! 15° turn) and take ⌊d / 0.25⌋ forward steps; every low-level action goes through the
//! simulator, which collides and slides.

use stbooster_scenes::geometry::{heading_of, wrap_angle, P2};
use stbooster_scenes::Action;
use stbooster_sim::{SimError, Simulator};

/// What the controller did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Executed {
    /// The position after each action.
    pub positions: Vec<[f64; 3]>,
    pub actions: Vec<Action>,
    /// The action budget ran out before the last target.
    pub out_of_budget: bool,
}

/// Drives the agent through `targets` in order, spending at most `budget` low-level actions.
pub fn go_through(
    sim: &mut dyn Simulator,
    targets: &[[f64; 3]],
    budget: usize,
) -> Result<Executed, SimError> {
    let cfg = sim.config().clone();
    let turn = cfg.turn_angle_deg.to_radians();
    let mut out = Executed::default();
    for t in targets {
        let pose = sim.pose()?;
        let d = P2::new(t[0] - pose.position[0], t[2] - pose.position[2]);
        if d.norm() < 1e-6 {
            continue;
        }
        let delta = wrap_angle(heading_of(d) - pose.heading);
        let turns = (delta / turn).round() as i64;
        let act = if turns > 0 {
            Action::TurnLeft
        } else {
            Action::TurnRight
        };
        let forwards = (d.norm() / cfg.forward_step_m).floor() as usize;
        for a in std::iter::repeat_n(act, turns.unsigned_abs() as usize)
            .chain(std::iter::repeat_n(Action::Forward, forwards))
        {
            if out.actions.len() >= budget {
                out.out_of_budget = true;
                return Ok(out);
            }
            let s = sim.step(a)?;
            out.actions.push(a);
            out.positions.push(s.pose.position);
        }
    }
    Ok(out)
}
