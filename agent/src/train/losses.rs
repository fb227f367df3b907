//! The pretraining and fine-tuning losses on one ST-Booster pass (SPEC §4): HSAP, cross-entropy
//! of BEVBert's fused logits against the teacher's token, and GAHP, the MSE between the predicted
//! GAH and `H*_t` for the next reference waypoint. (MLM is in [`super::mlm`].)

use candle_core::{Device, Tensor, D};
use stbooster_simbridge::Pose;

use crate::model::booster::PassOutput;
use crate::model::frame::world_to_ego;
use crate::model::gah::{gah_loss, gah_target, GahGrid};
use crate::model::nn::log_softmax;
use crate::model::policy::{argmax, ActionLayout, ActionLogits};
use crate::model::topo_map::{NodeId, STOP};
use crate::model::ModelConfig;

/// HSAP on a pass: `target` is the teacher's ghost (`None` = STOP). Returns the loss and whether
/// the fused logits' argmax already picks it; `None` when the target is not among the tokens.
/// With `expert_weight` > 0 the experts' own cross-entropies are added, times that weight
/// ([`expert_terms`]).
pub fn hsap(
    out: &PassOutput,
    target: Option<NodeId>,
    expert_weight: f64,
) -> candle_core::Result<Option<(Tensor, bool)>> {
    let id = target.unwrap_or(STOP);
    let Some(k) = out.tokens.iter().position(|&t| t == id) else {
        return Ok(None);
    };
    let logp = log_softmax(&out.logits.fused, D::Minus1)?;
    let fused: Vec<f32> = out.logits.fused.to_vec1()?;
    let mut loss = logp.get(k)?.neg()?;
    if expert_weight > 0.0 {
        loss = (loss + (expert_terms(&out.logits, &out.layout, k)? * expert_weight)?)?;
    }
    Ok(Some((loss, argmax(&fused) == k)))
}

/// The experts' own cross-entropies against the teacher's token `k` (DUET's pretraining adds
/// its global and local action losses to the fused one the same way): the graph expert `a^G`
/// over `[stop; visited (masked); ghosts]`, and, when the target is stop or a current
/// candidate, the grid expert over its local choices `[centre cell; current candidates' cells]`.
/// The inference rule reads `argmax a^G` first, which the fused loss alone does not train.
pub fn expert_terms(
    logits: &ActionLogits,
    layout: &ActionLayout,
    k: usize,
) -> candle_core::Result<Tensor> {
    let graph = log_softmax(&logits.graph, D::Minus1)?.get(k)?.neg()?;
    let local_k = if k == 0 {
        Some(0)
    } else {
        layout
            .current
            .iter()
            .position(|&(node, _)| node == k)
            .map(|i| i + 1)
    };
    let Some(j) = local_k else {
        return Ok(graph);
    };
    let cells: Vec<u32> = std::iter::once(layout.centre_cell)
        .chain(layout.current.iter().map(|&(_, c)| c))
        .map(|c| c as u32)
        .collect();
    let n = cells.len();
    let idx = Tensor::from_vec(cells, n, logits.grid.device())?;
    let local = logits.grid.index_select(&idx, 0)?;
    let grid = log_softmax(&local, D::Minus1)?.get(j)?.neg()?;
    graph + grid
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
    use crate::model::policy::NodeKind;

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
        let q = crate::model::frame::ego_to_world(pose.position, pose.heading, 2.0, 1.0);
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

    fn logits(graph: Vec<f32>, grid: Vec<f32>) -> ActionLogits {
        let dev = Device::Cpu;
        let n = graph.len();
        ActionLogits {
            graph: Tensor::from_vec(graph, n, &dev).unwrap(),
            fused: Tensor::zeros(n, candle_core::DType::F32, &dev).unwrap(),
            grid: Tensor::from_vec(grid.clone(), grid.len(), &dev).unwrap(),
            gamma: Tensor::new(&[0.5f32], &dev).unwrap(),
        }
    }

    /// The graph expert's cross-entropy always; the grid expert's over [centre; current cells]
    /// only when the target is stop or a current candidate.
    #[test]
    fn the_expert_terms_are_each_experts_cross_entropy() {
        use NodeKind::*;
        let layout = ActionLayout {
            kinds: vec![Stop, Visited, Ghost, Ghost],
            current: vec![(3, 2)],
            visited_cells: vec![],
            centre_cell: 1,
        };
        let l = logits(vec![0.0, -1e4, 1.0, 2.0], vec![5.0, 0.5, 1.5, 9.0]);
        let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        let ce_graph = |k: usize| lse(&[0.0, 1.0, 2.0]) - [0.0, 0.0, 1.0, 2.0][k];
        let ce_grid = |j: usize| lse(&[0.5, 1.5]) - [0.5, 1.5][j];
        let got = |k| {
            expert_terms(&l, &layout, k)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        // a ghost that is not a current candidate: the graph term alone
        assert!((got(2) - ce_graph(2)).abs() < 1e-5);
        // the current candidate at cell 2: both, the grid over cells [1, 2]
        assert!((got(3) - ce_graph(3) - ce_grid(1)).abs() < 1e-5);
        assert!((got(0) - ce_graph(0) - ce_grid(0)).abs() < 1e-5);
    }
}
