//! The pretraining and fine-tuning losses on one ST-Booster pass (SPEC §4): HSAP, cross-entropy
//! of BEVBert's fused logits against the teacher's token, and GAHP, the MSE between the predicted
//! GAH and `H*_t` for the next reference waypoint. (MLM is in [`super::mlm`].)

use candle_core::{Device, Tensor, D};
use stbooster_simbridge::Pose;

use crate::model::booster::PassOutput;
use crate::model::gah::{gah_loss, gah_target, GahGrid};
use crate::model::grid_map::world_to_ego;
use crate::model::nn::log_softmax;
use crate::model::policy::argmax;
use crate::model::topo_map::{NodeId, STOP};
use crate::model::ModelConfig;

/// HSAP on a pass: `target` is the teacher's ghost (`None` = STOP). Returns the loss and whether
/// the fused logits' argmax already picks it; `None` when the target is not among the tokens.
pub fn hsap(
    out: &PassOutput,
    target: Option<NodeId>,
) -> candle_core::Result<Option<(Tensor, bool)>> {
    let id = target.unwrap_or(STOP);
    let Some(k) = out.tokens.iter().position(|&t| t == id) else {
        return Ok(None);
    };
    let logp = log_softmax(&out.logits.fused, D::Minus1)?;
    let fused: Vec<f32> = out.logits.fused.to_vec1()?;
    Ok(Some((logp.get(k)?.neg()?, argmax(&fused) == k)))
}

/// `H*_t` for `next_reference` seen from `pose`, `[1, rows, cols]`.
pub fn gah_target_at(
    cfg: &ModelConfig,
    pose: &Pose,
    next_reference: [f64; 3],
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let g = GahGrid::new(&cfg.grid, &cfg.gah);
    let ego = world_to_ego(pose.position, pose.heading, next_reference);
    Tensor::from_vec(gah_target(ego, &g, &cfg.gah), (1, g.rows, g.cols), dev)
}

/// GAHP on a pass.
pub fn gahp(
    cfg: &ModelConfig,
    out: &PassOutput,
    pose: &Pose,
    next_reference: [f64; 3],
) -> candle_core::Result<Tensor> {
    let t = gah_target_at(cfg, pose, next_reference, out.gah.device())?;
    gah_loss(&out.gah, &t)
}

/// Mean of a list of scalar losses (`None` when empty).
pub fn mean(losses: &[Tensor]) -> candle_core::Result<Option<Tensor>> {
    if losses.is_empty() {
        return Ok(None);
    }
    let n = losses.len() as f64;
    Ok(Some((Tensor::stack(losses, 0)?.sum_all()? / n)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The GAHP target for a known next waypoint peaks at its cell with ρ = 10.
    #[test]
    fn the_gahp_target_peaks_at_the_next_waypoint_with_rho() {
        let cfg = ModelConfig::tiny();
        let g = GahGrid::new(&cfg.grid, &cfg.gah);
        // agent at the origin facing +x? heading 0 faces −z in the habitat frame; put the waypoint
        // 2 m ahead and 1 m to the left in ego terms through world_to_ego's inverse
        let pose = Pose {
            position: [1.0, 0.0, 2.0],
            heading: 0.7,
        };
        let q = crate::model::grid_map::ego_to_world(pose.position, pose.heading, 2.0, 1.0);
        let t = gah_target_at(&cfg, &pose, q, &Device::Cpu).unwrap();
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let k = argmax(&v);
        let (r, c) = (k / g.cols, k % g.cols);
        let (f, l) = g.cell_centre_ego(r, c);
        assert!(
            (f - 2.0).abs() <= g.cell_m / 2.0 + 1e-9 && (l - 1.0).abs() <= g.cell_m / 2.0 + 1e-9,
            "peak at ({f}, {l})"
        );
        assert!((v[k] - cfg.gah.rho as f32).abs() < 1e-4, "peak {}", v[k]);
    }
}
