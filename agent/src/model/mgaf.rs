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

/// What one ST-Booster pass reads, for a batch of `B` agents' maps: each item's tokens (stop
/// first, then visited, then ghosts) fill the first rows of its `N`-row slice, `N` the batch's
/// largest graph; the rows past an item's own tokens are padding (zeros), kept out of TCMT's
/// self-attention by `node_mask` and out of Node2Cell by `node_to_cell`'s zero columns. Every
/// item has the same grid (`C` cells); instructions are padded to the longest, masked in
/// `text_mask`.
#[derive(Debug, Clone)]
pub struct MgafInputs<'a> {
    /// `G_t`: node features `[B, N, h]`.
    pub nodes: Tensor,
    /// Each item's nodes' cell sources (its node count is the length).
    pub sources: Vec<&'a [CellSource]>,
    /// Step embedding ids `[B · N]` row-major (padding: any id).
    pub steps: Vec<u32>,
    /// 7-d position features `[B, N, 7]`.
    pub positions: Tensor,
    /// Graph distances `[B, N, N]` (metres).
    pub distances: Tensor,
    /// The padded nodes' additive key mask `[B, 1, 1, N]` (`0` / `-1e4`), `None` when no item
    /// is padded.
    pub node_mask: Option<Tensor>,
    /// `M_t`: grid cells `[B, C, h]`.
    pub cells: Tensor,
    /// Each item's non-empty cells `[C]`.
    pub nonempty: Vec<&'a [bool]>,
    /// Cell position features `[C, 3]` (the same grid for every item).
    pub cell_positions: Tensor,
    /// Cell navigability types `[B · C]` row-major.
    pub nav: Vec<u32>,
    /// Node2Cell's weights `[B, C, N]`: column `i` is `D_i` for a visited node within `U_b` of
    /// the agent, zeros otherwise (padding included).
    pub node_to_cell: Tensor,
    /// Instructions `[B, L, h]` and their additive mask `[B, 1, 1, L]`.
    pub text: Tensor,
    pub text_mask: Option<Tensor>,
    /// TCMT's and GCMT's cross-attention keys and values of `text` ([`Mgaf::text_keys`],
    /// [`TextKeys::batch`]), else projected in this pass.
    pub text_keys: Option<&'a TextKeys>,
    /// The room channel's node features `[B, N, semantic::FEATURES]` (`model.semantic_rooms`),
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

impl TextKeys {
    /// Several instructions' keys (each of batch 1) as one batch, each padded with zero rows to
    /// `len` tokens (the batch's mask keeps them out); one instruction's keys unpadded are
    /// themselves.
    pub fn batch(items: &[&TextKeys], len: usize) -> Result<TextKeys> {
        let Some(first) = items.first() else {
            candle_core::bail!("text keys: an empty batch");
        };
        let stack = |pick: fn(&TextKeys) -> &[Keys]| -> Result<Vec<Keys>> {
            (0..pick(first).len())
                .map(|layer| {
                    let per_item = items
                        .iter()
                        .map(|k| {
                            pick(k).get(layer).ok_or_else(|| {
                                candle_core::Error::Msg(format!(
                                    "text keys: {} layers in one item, fewer in another",
                                    pick(first).len()
                                ))
                            })
                        })
                        .collect::<Result<Vec<_>>>()?;
                    Keys::batch(&per_item, len)
                })
                .collect()
        };
        Ok(TextKeys {
            tcmt: stack(|k| &k.tcmt)?,
            gcmt: stack(|k| &k.gcmt)?,
        })
    }
}

/// What it gives back for one item.
#[derive(Debug, Clone)]
pub struct MgafOutputs {
    /// `G̃^f`, `[1, N, h]` (the item's own nodes).
    pub graph: Tensor,
    /// `M̃^f`, `[1, C, h]`.
    pub grid: Tensor,
    /// The `n'` Cell2Node gave the current visited node (first pass), `[h]`.
    pub current_cell_feature: Option<Tensor>,
}

/// What it gives back for the batch.
#[derive(Debug, Clone)]
pub struct MgafBatchOutputs {
    /// `G̃^f`, `[B, N, h]` (padding rows included).
    pub graph: Tensor,
    /// `M̃^f`, `[B, C, h]`.
    pub grid: Tensor,
    /// Each item's current visited node's `n'` (first pass), `[h]`.
    pub current_cell_features: Vec<Option<Tensor>>,
}

impl MgafBatchOutputs {
    /// Item `b`'s outputs, its graph cut to its own `nodes` rows.
    pub fn item(&self, b: usize, nodes: usize) -> Result<MgafOutputs> {
        Ok(MgafOutputs {
            graph: self.graph.narrow(0, b, 1)?.narrow(1, 0, nodes)?,
            grid: self.grid.narrow(0, b, 1)?,
            current_cell_feature: self.current_cell_features.get(b).cloned().flatten(),
        })
    }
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

    pub fn forward(&self, x: &MgafInputs) -> Result<MgafBatchOutputs> {
        let (b, n, _) = x.nodes.dims3()?;
        if x.sources.len() != b || x.nonempty.len() != b {
            candle_core::bail!(
                "mgaf: {b} items of nodes but {} of cell sources and {} of non-empty flags",
                x.sources.len(),
                x.nonempty.len()
            );
        }
        let mut g = x.nodes.clone();
        let mut m = x.cells.clone();
        let mut current = vec![];
        for pass in 0..self.passes {
            // 1. Cell2Node, item by item, each padded to the batch's nodes
            let mut rows = Vec::with_capacity(b);
            for (i, (sources, nonempty)) in x.sources.iter().zip(&x.nonempty).enumerate() {
                let (g_prime, cur) = self.cell2node.forward(&m.get(i)?, nonempty, sources)?;
                if pass == 0 {
                    current.push(cur);
                }
                let pad = n.checked_sub(sources.len()).ok_or_else(|| {
                    candle_core::Error::Msg(format!(
                        "mgaf: item {i} has {} nodes, more than the batch's {n}",
                        sources.len()
                    ))
                })?;
                rows.push(g_prime.pad_with_zeros(0, 0, pad)?.unsqueeze(0)?);
            }
            let g_prime = Tensor::cat(&rows, 0)?;
            // 2. GF (without MGAF the nodes keep their own features)
            let gf = if self.fuse {
                self.gf.forward(&Tensor::cat(&[&g_prime, &g], 2)?)?
            } else {
                g.clone()
            };
            // 3. TCMT
            let gf = if pass == 0 {
                self.ne
                    .forward(&gf, &x.steps, &x.positions, x.semantic.as_ref())?
            } else {
                gf
            };
            let g_tilde = self.tcmt.forward(
                &gf,
                &x.text,
                x.text_mask.as_ref(),
                &x.distances,
                x.node_mask.as_ref(),
                x.text_keys.map(|k| k.tcmt.as_slice()),
            )?;
            // 4. GCMT
            let me = if pass == 0 {
                self.ce.forward(&m, &x.cell_positions, &x.nav)?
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
                let projected = x.node_to_cell.matmul(&g_tilde)?;
                self.mf.forward(&Tensor::cat(&[&projected, &m_tilde], 2)?)?
            } else {
                m_tilde
            };
            g = g_tilde;
        }
        Ok(MgafBatchOutputs {
            graph: g,
            grid: m,
            current_cell_features: current,
        })
    }
}
