//! MGAF, the multi-granularity aligned fusion module (paper §MGAF, SPEC §3), one pass:
//!
//! 1. Cell2Node: `G'` from the grid;
//! 2. GF: `G^f = LN(Linear([G'; G]))`;
//! 3. TCMT: `G̃^f = TCMT(NE(G^f), I)`;
//! 4. GCMT: `M̃ = GCMT(CE(M_t), I)`;
//! 5. Node2Cell: `M̃^f = MF([Σ_i D_i ⊙ ñ_i ; M̃])` with `MF = LN(Linear(2h → h))`.
//!
//! `model.ablation.mgaf = false` (the paper's "w/o MGAF") skips steps 2's fusion and 5: the nodes
//! enter TCMT with their own features and GCMT's output is the grid's. Cell2Node still gives the
//! current node's cell feature, which the map stores.
//!
//! With more than one pass, a pass's outputs are the next pass's `G` and `M` (NE and CE, the
//! embeddings, are added in the first pass only).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::cell2node::{Cell2Node, CellSource};
use super::gcmt::{CellEmbedding, Gcmt};
use super::nn::{Dropout, Keys, LinearLn};
use super::tcmt::{NodeEmbedding, Tcmt};
use super::ModelConfig;

/// What one ST-Booster pass reads (batch of 1: one agent's maps).
#[derive(Debug, Clone)]
pub struct MgafInputs<'a> {
    /// `G_t`: node features `[1, N, h]` (stop first, then visited, then ghosts).
    pub nodes: Tensor,
    pub sources: &'a [CellSource],
    /// Step embedding ids `[N]`.
    pub steps: &'a [u32],
    /// 7-d position features `[1, N, 7]`.
    pub positions: Tensor,
    /// Graph distances `[1, N, N]` (metres).
    pub distances: Tensor,
    /// `M_t`: grid cells `[1, C, h]`.
    pub cells: Tensor,
    pub nonempty: &'a [bool],
    /// Cell position features `[C, 3]`.
    pub cell_positions: Tensor,
    /// Cell navigability types `[C]`.
    pub nav: &'a [u32],
    /// Node2Cell's weights `[C, N]`: column `i` is `D_i` for a visited node within `U_b` of the
    /// agent, zeros otherwise.
    pub node_to_cell: Tensor,
    /// Instruction `[1, L, h]` and its additive mask `[1, 1, 1, L]`.
    pub text: Tensor,
    pub text_mask: Option<Tensor>,
    /// TCMT's and GCMT's cross-attention keys and values of `text` ([`Mgaf::text_keys`]),
    /// else projected in this pass.
    pub text_keys: Option<&'a TextKeys>,
    /// The room channel's node features `[1, N, semantic::FEATURES]` (`model.semantic_rooms`),
    /// added by NE.
    pub semantic: Option<Tensor>,
}

/// The instruction's keys and values in every cross-attention layer of TCMT and GCMT (the same
/// in every pass: the passes share the layers).
#[derive(Debug, Clone)]
pub struct TextKeys {
    tcmt: Vec<Keys>,
    gcmt: Vec<Keys>,
}

/// What it gives back.
#[derive(Debug, Clone)]
pub struct MgafOutputs {
    /// `G̃^f`, `[1, N, h]`.
    pub graph: Tensor,
    /// `M̃^f`, `[1, C, h]`.
    pub grid: Tensor,
    /// The `n'` Cell2Node gave the current visited node (first pass), `[h]`.
    pub current_cell_feature: Option<Tensor>,
}

#[derive(Debug, Clone)]
pub struct Mgaf {
    cell2node: Cell2Node,
    gf: LinearLn,
    ne: NodeEmbedding,
    tcmt: Tcmt,
    ce: CellEmbedding,
    gcmt: Gcmt,
    mf: LinearLn,
    passes: usize,
    /// `model.ablation.mgaf`: Cell2Node → GF and Node2Cell → MF on (else skipped).
    fuse: bool,
}

impl Mgaf {
    /// `dropout`: the network's transformer dropout ([`crate::model::nn::Dropout`]).
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, dropout: &Dropout) -> Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        Ok(Mgaf {
            cell2node: Cell2Node::new(vb.pp("cell2node"), h)?,
            gf: LinearLn::new(vb.pp("gf"), 2 * h, h, eps)?,
            ne: NodeEmbedding::new(vb.pp("node_embedding"), cfg)?,
            tcmt: Tcmt::new(vb.pp("tcmt"), cfg, dropout)?,
            ce: CellEmbedding::new(vb.pp("cell_embedding"), cfg)?,
            gcmt: Gcmt::new(vb.pp("gcmt"), cfg, dropout)?,
            mf: LinearLn::new(vb.pp("mf"), 2 * h, h, eps)?,
            passes: cfg.mgaf_passes.max(1),
            fuse: cfg.ablation.mgaf,
        })
    }

    /// The cross-attention keys and values of `text: [1, L, h]` for [`MgafInputs::text_keys`].
    pub fn text_keys(&self, text: &Tensor) -> Result<TextKeys> {
        Ok(TextKeys {
            tcmt: self.tcmt.text_keys(text)?,
            gcmt: self.gcmt.text_keys(text)?,
        })
    }

    pub fn cell2node(&self) -> &Cell2Node {
        &self.cell2node
    }

    pub fn tcmt(&self) -> &Tcmt {
        &self.tcmt
    }

    pub fn gcmt(&self) -> &Gcmt {
        &self.gcmt
    }

    pub fn forward(&self, x: &MgafInputs) -> Result<MgafOutputs> {
        let mut g = x.nodes.clone();
        let mut m = x.cells.clone();
        let mut current = None;
        for pass in 0..self.passes {
            // 1. Cell2Node
            let (g_prime, cur) = self
                .cell2node
                .forward(&m.squeeze(0)?, x.nonempty, x.sources)?;
            if pass == 0 {
                current = cur;
            }
            // 2. GF (without MGAF the nodes keep their own features)
            let gf = if self.fuse {
                self.gf
                    .forward(&Tensor::cat(&[&g_prime.unsqueeze(0)?, &g], 2)?)?
            } else {
                g.clone()
            };
            // 3. TCMT
            let gf = if pass == 0 {
                self.ne
                    .forward(&gf, x.steps, &x.positions, x.semantic.as_ref())?
            } else {
                gf
            };
            let g_tilde = self.tcmt.forward(
                &gf,
                &x.text,
                x.text_mask.as_ref(),
                &x.distances,
                None,
                x.text_keys.map(|k| k.tcmt.as_slice()),
            )?;
            // 4. GCMT
            let me = if pass == 0 {
                self.ce.forward(&m, &x.cell_positions, x.nav)?
            } else {
                m.clone()
            };
            let m_tilde = self.gcmt.forward(
                &me,
                &x.text,
                x.text_mask.as_ref(),
                x.text_keys.map(|k| k.gcmt.as_slice()),
            )?;
            // 5. Node2Cell + MF
            m = if self.fuse {
                let projected = x.node_to_cell.matmul(&g_tilde.squeeze(0)?)?.unsqueeze(0)?;
                self.mf.forward(&Tensor::cat(&[&projected, &m_tilde], 2)?)?
            } else {
                m_tilde
            };
            g = g_tilde;
        }
        Ok(MgafOutputs {
            graph: g,
            grid: m,
            current_cell_feature: current,
        })
    }
}
