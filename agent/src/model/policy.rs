//! The hybrid action (paper Eqs. action_score / action_fuse, SPEC §3 "Action (HSAP)"): the graph
//! expert `a^G = FFN(G̃^f)` over the tokens `[stop; visited; ghosts]` (visited nodes masked), the
//! grid expert `a^M = FFN(M̃^f)` over cells (a current candidate's local logit is its cell's,
//! stop's is the centre cell's), and the gate `γ = sigmoid(FFN([stop token; centre cell]))`.
//!
//! Training uses BEVBert's fused logits: stop and current candidates get `γ·a^G + (1−γ)·a^M`,
//! other ghosts `γ·a^G + (1−γ)·a^bw`, where the backtrack logit `a^bw` is the sum of the grid
//! expert's logits on the cells holding earlier visited nodes (DUET's "going back" evidence; our
//! reading of SPEC's "a backtrack logit"). Inference follows the paper's rule: if the graph
//! expert's best action is stop or a current candidate, decide by the fused logits among stop and
//! the current candidates; otherwise take the graph expert's choice.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::nn::Head;
use super::ModelConfig;

/// Logit given to masked (visited) nodes.
pub const MASKED: f32 = -1e4;

/// Kinds of graph tokens, in the order the model sees them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Stop,
    Visited,
    Ghost,
}

/// What the action heads need besides the features.
#[derive(Debug, Clone)]
pub struct ActionLayout {
    pub kinds: Vec<NodeKind>,
    /// `(node index, cell index)` of each current candidate (a ghost made or merged this step).
    pub current: Vec<(usize, usize)>,
    /// Cells holding earlier visited nodes (backtrack evidence).
    pub visited_cells: Vec<usize>,
    /// The centre cell (the agent).
    pub centre_cell: usize,
}

/// The heads' outputs, all for batch 1.
#[derive(Debug, Clone)]
pub struct ActionLogits {
    /// `a^G`, `[N]`, visited masked.
    pub graph: Tensor,
    /// `a^M` per cell, `[C]`.
    pub grid: Tensor,
    /// `γ`, `[1]`.
    pub gamma: Tensor,
    /// BEVBert's fused logits over nodes, `[N]` (training target space), visited masked
    /// whatever γ.
    pub fused: Tensor,
}

/// The expert a model is trained and run with (`model.ablation.expert`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainedExpert {
    #[default]
    Hybrid,
    Graph,
    Grid,
}

impl TrainedExpert {
    /// The gate's fixed value (`None`: learned).
    pub fn fixed_gate(self) -> Option<f64> {
        match self {
            TrainedExpert::Hybrid => None,
            TrainedExpert::Graph => Some(1.0),
            TrainedExpert::Grid => Some(0.0),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Policy {
    graph: Head,
    grid: Head,
    gate: Head,
    fixed_gate: Option<f64>,
}

impl Policy {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        Ok(Policy {
            graph: Head::new(vb.pp("graph_expert"), h, h, 1, eps)?,
            grid: Head::new(vb.pp("grid_expert"), h, h, 1, eps)?,
            gate: Head::new(vb.pp("gate"), 2 * h, h, 1, eps)?,
            fixed_gate: cfg.ablation.expert.fixed_gate(),
        })
    }

    /// `graph: [1, N, h]` (G̃^f), `grid: [1, C, h]` (M̃^f).
    pub fn forward(
        &self,
        graph: &Tensor,
        grid: &Tensor,
        layout: &ActionLayout,
    ) -> Result<ActionLogits> {
        let dev = graph.device();
        let n = layout.kinds.len();
        let mask: Vec<f32> = layout
            .kinds
            .iter()
            .map(|k| if *k == NodeKind::Visited { MASKED } else { 0.0 })
            .collect();
        let keep: Vec<f32> = layout
            .kinds
            .iter()
            .map(|k| (*k != NodeKind::Visited) as u8 as f32)
            .collect();
        let keep = Tensor::from_vec(keep, n, dev)?;
        let mask = Tensor::from_vec(mask, n, dev)?;
        let a_g = self.graph.forward(graph)?.squeeze(0)?.squeeze(D::Minus1)?;
        let a_g = (a_g.broadcast_mul(&keep)? + &mask)?;
        let a_m = self.grid.forward(grid)?.squeeze(0)?.squeeze(D::Minus1)?;
        let stop_tok = graph.get(0)?.get(0)?;
        let centre = grid.get(0)?.get(layout.centre_cell)?;
        let gamma = match self.fixed_gate {
            Some(g) => Tensor::full(g as f32, 1, dev)?,
            None => candle_nn::ops::sigmoid(
                &self
                    .gate
                    .forward(&Tensor::cat(&[&stop_tok, &centre], 0)?.unsqueeze(0)?)?
                    .squeeze(0)?,
            )?,
        };
        // local logit per node: stop → centre cell, current candidates → their cell,
        // other ghosts → the backtrack logit, visited → 0 (masked anyway)
        let mut cell_of_node: Vec<Option<usize>> = vec![None; n];
        cell_of_node[0] = Some(layout.centre_cell);
        for &(node, cell) in &layout.current {
            cell_of_node[node] = Some(cell);
        }
        let bw = if layout.visited_cells.is_empty() {
            Tensor::zeros(1, a_m.dtype(), dev)?
        } else {
            let k = layout.visited_cells.len();
            let idx: Vec<u32> = layout.visited_cells.iter().map(|&c| c as u32).collect();
            a_m.index_select(&Tensor::from_vec(idx, k, dev)?, 0)?
                .sum_keepdim(0)?
        };
        let mut local = Vec::with_capacity(n);
        for (i, kind) in layout.kinds.iter().enumerate() {
            local.push(match (cell_of_node[i], kind) {
                (Some(c), _) => a_m.get(c)?.unsqueeze(0)?,
                (None, NodeKind::Ghost) => bw.clone(),
                (None, _) => Tensor::zeros(1, a_m.dtype(), dev)?,
            });
        }
        let local = Tensor::cat(&local, 0)?;
        // visited nodes masked after the fusion: masking a^G alone would scale the mask by γ,
        // which γ = 0 (grid-only) cancels
        let fused = (a_g.broadcast_mul(&gamma)? + local.broadcast_mul(&(1.0 - &gamma)?)?)?;
        let fused = ((fused * &keep)? + &mask)?;
        Ok(ActionLogits {
            graph: a_g,
            grid: a_m,
            gamma,
            fused,
        })
    }
}

/// Which expert decides at inference (the paper's expert ablation; LSR and GSR).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum Expert {
    /// The paper's rule over both experts ([`decide`]).
    #[default]
    Hybrid,
    /// The graph expert alone: the best of a^G over STOP and every ghost.
    Graph,
    /// The grid expert alone: the best of a^M over STOP (the centre cell) and the current
    /// candidates' cells.
    Grid,
    /// The argmax of the fused logits that HSAP trains (BEVBert's training-time action).
    Fused,
}

/// The chosen node index under `expert`.
pub fn decide_expert(
    logits: &ActionLogits,
    layout: &ActionLayout,
    expert: Expert,
) -> Result<usize> {
    match expert {
        Expert::Hybrid => decide(logits, layout),
        Expert::Graph => Ok(argmax(&logits.graph.to_vec1::<f32>()?)),
        Expert::Fused => Ok(argmax(&logits.fused.to_vec1::<f32>()?)),
        Expert::Grid => {
            let a_m: Vec<f32> = logits.grid.to_vec1()?;
            let mut best = (a_m[layout.centre_cell], 0usize);
            for &(node, cell) in &layout.current {
                if a_m[cell] > best.0 {
                    best = (a_m[cell], node);
                }
            }
            Ok(best.1)
        }
    }
}

/// [`decide_expert`] after `margin` is taken from the stop action's logits (the graph
/// expert's and the fused ones at node 0, the grid expert's at the centre cell): the agent stops
/// only where stop wins by `margin` (`eval.stop_margin`; not in the paper). 0 is the paper's rule.
pub fn decide_with_margin(
    logits: &ActionLogits,
    layout: &ActionLayout,
    expert: Expert,
    margin: f32,
) -> Result<usize> {
    if margin == 0.0 {
        return decide_expert(logits, layout, expert);
    }
    let lowered = |t: &Tensor, i: usize| -> Result<Tensor> {
        let mut v: Vec<f32> = t.to_vec1()?;
        if let Some(x) = v.get_mut(i) {
            *x -= margin;
        }
        let n = v.len();
        Tensor::from_vec(v, n, t.device())
    };
    let shifted = ActionLogits {
        graph: lowered(&logits.graph, 0)?,
        grid: lowered(&logits.grid, layout.centre_cell)?,
        gamma: logits.gamma.clone(),
        fused: lowered(&logits.fused, 0)?,
    };
    decide_expert(&shifted, layout, expert)
}

/// The paper's inference rule; returns the chosen node index (0 = stop).
pub fn decide(logits: &ActionLogits, layout: &ActionLayout) -> Result<usize> {
    let g: Vec<f32> = logits.graph.to_vec1()?;
    let fused: Vec<f32> = logits.fused.to_vec1()?;
    let best_g = argmax(&g);
    let local: Vec<usize> = std::iter::once(0)
        .chain(layout.current.iter().map(|&(n, _)| n))
        .collect();
    if local.contains(&best_g) {
        Ok(*local
            .iter()
            .max_by(|&&a, &&b| fused[a].total_cmp(&fused[b]).then(b.cmp(&a)))
            .unwrap_or(&0))
    } else {
        Ok(best_g)
    }
}

/// Index of the largest value (the first on ties).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn logits(graph: Vec<f32>, fused: Vec<f32>) -> ActionLogits {
        let dev = Device::Cpu;
        let n = graph.len();
        ActionLogits {
            graph: Tensor::from_vec(graph, n, &dev).unwrap(),
            grid: Tensor::zeros(9, candle_core::DType::F32, &dev).unwrap(),
            gamma: Tensor::new(&[0.5f32], &dev).unwrap(),
            fused: Tensor::from_vec(fused, n, &dev).unwrap(),
        }
    }

    fn layout() -> ActionLayout {
        // stop, visited, current ghost (node 2), far ghost (node 3)
        ActionLayout {
            kinds: vec![
                NodeKind::Stop,
                NodeKind::Visited,
                NodeKind::Ghost,
                NodeKind::Ghost,
            ],
            current: vec![(2, 5)],
            visited_cells: vec![],
            centre_cell: 4,
        }
    }

    /// Visited nodes are masked in the fused logits whatever the gate: with γ = 0 (the grid-only
    /// variant) the mask must not vanish with the graph expert's share, or a visited node enters
    /// HSAP's cross-entropy and can win the fused argmax.
    #[test]
    fn visited_nodes_are_masked_in_the_fused_logits_for_every_gate() {
        use crate::model::policy::TrainedExpert;
        use candle_nn::VarMap;
        for expert in [
            TrainedExpert::Grid,
            TrainedExpert::Graph,
            TrainedExpert::Hybrid,
        ] {
            let mut cfg = crate::model::ModelConfig::tiny();
            cfg.ablation.expert = expert;
            let vm = VarMap::new();
            let vb =
                crate::model::init::seeded_builder(&vm, 9, candle_core::DType::F32, &Device::Cpu);
            let policy = Policy::new(vb, &cfg).unwrap();
            let graph = Tensor::randn(0f32, 1.0, (1, 4, cfg.hidden), &Device::Cpu).unwrap();
            let grid = Tensor::randn(0f32, 1.0, (1, 9, cfg.hidden), &Device::Cpu).unwrap();
            let l = policy.forward(&graph, &grid, &layout()).unwrap();
            let fused: Vec<f32> = l.fused.to_vec1().unwrap();
            assert_eq!(
                fused[1], MASKED,
                "{expert:?}: the visited node's fused logit"
            );
            assert!(
                fused[0] > MASKED / 2.0 && fused[2] > MASKED / 2.0,
                "{expert:?}: {fused:?}"
            );
            assert_ne!(decide_expert(&l, &layout(), Expert::Fused).unwrap(), 1);
        }
    }

    #[test]
    fn inference_takes_the_graph_expert_for_a_far_ghost() {
        // the graph expert prefers the far ghost 3; the fused logits would prefer the current
        // candidate 2, but fusion applies only among stop and current candidates
        let l = logits(vec![0.1, MASKED, 0.5, 2.0], vec![0.0, MASKED, 3.0, 1.0]);
        assert_eq!(decide(&l, &layout()).unwrap(), 3);
    }

    #[test]
    fn a_stop_margin_keeps_a_narrow_stop_from_winning() {
        // graph expert: stop by 0.5 over the current candidate 2; fused: stop by 0.3
        let l = logits(vec![2.0, MASKED, 1.5, 0.0], vec![1.0, MASKED, 0.7, 0.0]);
        for e in [Expert::Hybrid, Expert::Graph, Expert::Fused] {
            assert_eq!(
                decide_with_margin(&l, &layout(), e, 0.0).unwrap(),
                0,
                "{e:?}"
            );
            assert_eq!(
                decide_with_margin(&l, &layout(), e, 0.0).unwrap(),
                decide_expert(&l, &layout(), e).unwrap()
            );
            // a margin above the lead moves the decision to the candidate
            assert_eq!(
                decide_with_margin(&l, &layout(), e, 0.6).unwrap(),
                2,
                "{e:?}"
            );
            // below it stop still wins
            assert_eq!(
                decide_with_margin(&l, &layout(), e, 0.2).unwrap(),
                0,
                "{e:?}"
            );
        }
        // the logits themselves are left as they were (the records' stop probability)
        assert_eq!(l.fused.to_vec1::<f32>().unwrap()[0], 1.0);
    }

    #[test]
    fn inference_fuses_when_the_graph_expert_picks_a_current_candidate_or_stop() {
        // graph expert: current candidate 2; fused prefers stop → stop
        let l = logits(vec![0.1, MASKED, 0.5, 0.2], vec![2.0, MASKED, 1.0, 5.0]);
        assert_eq!(decide(&l, &layout()).unwrap(), 0);
        // graph expert: stop; fused prefers the current candidate (the far ghost is not eligible)
        let l = logits(vec![1.0, MASKED, 0.5, 0.2], vec![0.0, MASKED, 1.0, 5.0]);
        assert_eq!(decide(&l, &layout()).unwrap(), 2);
    }

    #[test]
    fn a_forced_expert_decides_alone() {
        let mut l = logits(vec![0.1, MASKED, 0.5, 2.0], vec![0.0, MASKED, 3.0, 1.0]);
        assert_eq!(decide_expert(&l, &layout(), Expert::Graph).unwrap(), 3);
        assert_eq!(decide_expert(&l, &layout(), Expert::Hybrid).unwrap(), 3);
        // the grid expert sees only stop (centre cell 4) and the current candidate (cell 5)
        let mut grid = vec![0f32; 9];
        grid[5] = 1.0;
        grid[8] = 9.0; // not a candidate's cell: ignored
        l.grid = Tensor::from_vec(grid.clone(), 9, &Device::Cpu).unwrap();
        assert_eq!(decide_expert(&l, &layout(), Expert::Grid).unwrap(), 2);
        grid[4] = 2.0;
        l.grid = Tensor::from_vec(grid, 9, &Device::Cpu).unwrap();
        assert_eq!(decide_expert(&l, &layout(), Expert::Grid).unwrap(), 0);
    }
}
