//! Trainable building blocks with an intact autograd graph.
//!
//! candle's fused `layer_norm`, `softmax_last_dim` and `rms_norm` (and `candle_nn::LayerNorm` on
//! contiguous input) return correct values but no gradient: `backward()` succeeds and the
//! parameters behind them silently receive zeros. Every trainable path here uses our own fused
//! kernels with their backward ([`super::kernels`]: LayerNorm, softmax, GELU) or primitive
//! compositions instead; `tests::every_parameter_gets_a_gradient` guards it.
//!
//! Weight names follow Hugging Face's BERT layout (`attention.self.query`, `LayerNorm`, …) so that
//! pretrained text encoders load into the same modules.
//!
//! The transformer layers start as BERT's do (`BertPreTrainedModel._init_weights`): every linear
//! map of attention (Q/K/V, output) and of the FFN normal with σ = [`BERT_INIT_STD`], biases 0,
//! LayerNorm gain 1 and bias 0 ([`bert_linear`], [`bert_embedding`] for the from-scratch
//! embedding tables). A pretrained encoder built from these modules (the text encoder) has every
//! one of these weights overwritten when it loads. [`Dropout`] is BERT's `hidden_dropout_prob` /
//! `attention_probs_dropout_prob`, active only inside a training pass.

use std::sync::{Arc, Mutex};

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Embedding, Init, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// BERT's `initializer_range`: the σ of every from-scratch transformer weight and embedding.
pub const BERT_INIT_STD: f64 = 0.02;

/// A linear map `y = x · Wᵀ + b` over the last dimension: `candle_nn::Linear`'s variables
/// (`weight: [out, in]`, `bias: [out]`), names and use, as one kernel with its backward
/// ([`super::kernels::linear`]: the same values, and the weight's gradient in the weight's own
/// layout, where candle's autograd of `x.matmul(&w.t())` adds a transposed copy at each use).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear { weight, bias }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// `relu(self.forward(x))`, the ReLU in the product's own pass where the map has a bias.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        match &self.bias {
            Some(b) => super::kernels::linear_relu(x, &self.weight, b),
            None => self.forward(x)?.relu(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        super::kernels::linear(x, &self.weight, self.bias.as_ref())
    }
}

/// A linear map initialised as `candle_nn::linear` does (the same draws from a seeded builder):
/// the weight Kaiming-normal, the bias uniform in ±1/√in.
pub fn linear(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints(
        (dout, din),
        "weight",
        candle_nn::init::DEFAULT_KAIMING_NORMAL,
    )?;
    let bound = 1.0 / (din as f64).sqrt();
    let b = vb.get_with_hints(
        dout,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Linear::new(w, Some(b)))
}

/// A linear map `din → dout` with BERT's init (weight `N(0, 0.02²)`, bias 0), HF names.
pub fn bert_linear(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints(
        (dout, din),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: BERT_INIT_STD,
        },
    )?;
    let b = vb.get_with_hints(dout, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// An embedding table `[n, dim]` with BERT's init (`N(0, 0.02²)`; candle's `embedding` draws
/// `N(0, 1)`).
pub fn bert_embedding(n: usize, dim: usize, vb: VarBuilder) -> Result<Embedding> {
    let w = vb.get_with_hints(
        (n, dim),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: BERT_INIT_STD,
        },
    )?;
    Ok(Embedding::new(w, dim))
}

/// Dropout with probability `p` (SPEC §3: 0.1; `model.dropout`), shared by every transformer
/// layer of a network: a clone is the same switch. It acts only while a [`DropoutGuard`] from
/// [`Dropout::train`] is alive, drawing its masks from a ChaCha8 stream seeded by the caller
/// (candle's own dropout draws from an RNG that cannot be seeded), so that a training run is
/// bit-identical on CPU and a resumed one continues exactly; otherwise (evaluation, inference)
/// it is the identity. Kept values are scaled by `1/(1−p)` (inverted dropout), so the expected
/// activation is the same in training and at inference.
#[derive(Debug, Clone)]
pub struct Dropout {
    p: f64,
    rng: Arc<Mutex<Option<ChaCha8Rng>>>,
}

/// Keeps a [`Dropout`] in training mode; dropping it switches the dropout off again.
#[derive(Debug)]
#[must_use = "dropout is active only while the guard lives"]
pub struct DropoutGuard {
    rng: Arc<Mutex<Option<ChaCha8Rng>>>,
}

impl Drop for DropoutGuard {
    fn drop(&mut self) {
        *self.rng.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

impl Dropout {
    /// Dropout `p` (clamped to `[0, 1)`), off until [`Dropout::train`].
    pub fn new(p: f64) -> Self {
        let p = if p.is_finite() {
            p.clamp(0.0, 0.999)
        } else {
            0.0
        };
        Dropout {
            p,
            rng: Arc::new(Mutex::new(None)),
        }
    }

    /// No dropout ever (a frozen pretrained encoder's layers).
    pub fn off() -> Self {
        Dropout::new(0.0)
    }

    pub fn p(&self) -> f64 {
        self.p
    }

    /// Switches dropout on for a training pass, its masks drawn from a stream seeded by `seed`,
    /// until the guard is dropped.
    pub fn train(&self, seed: u64) -> DropoutGuard {
        *self.rng.lock().unwrap_or_else(|e| e.into_inner()) = Some(ChaCha8Rng::seed_from_u64(seed));
        DropoutGuard {
            rng: self.rng.clone(),
        }
    }

    /// Whether a training pass holds the switch.
    pub fn is_training(&self) -> bool {
        self.rng
            .lock()
            .map(|r| r.is_some())
            .unwrap_or_else(|e| e.into_inner().is_some())
    }

    /// `x` with dropout applied in a training pass; `x` itself otherwise.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        match self.mask(x.shape(), x.dtype(), x.device())? {
            Some(mask) => x.mul(&mask),
            None => Ok(x.clone()),
        }
    }

    /// The mask [`Dropout::apply`] multiplies a tensor of `shape` by (0 or `1 / (1 − p)`, drawn
    /// in row-major order), or `None` outside a training pass: for a kernel that applies the
    /// dropout itself (the fused attention's probabilities).
    pub fn mask(
        &self,
        shape: impl Into<candle_core::Shape>,
        dtype: DType,
        device: &candle_core::Device,
    ) -> Result<Option<Tensor>> {
        if self.p <= 0.0 {
            return Ok(None);
        }
        let mut guard = self.rng.lock().unwrap_or_else(|e| e.into_inner());
        let Some(rng) = guard.as_mut() else {
            return Ok(None);
        };
        let shape = shape.into();
        let scale = (1.0 / (1.0 - self.p)) as f32;
        let p = self.p;
        let mask: Vec<f32> = (0..shape.elem_count())
            .map(|_| if rng.gen_bool(p) { 0.0 } else { scale })
            .collect();
        drop(guard);
        Ok(Some(
            Tensor::from_vec(mask, shape, device)?.to_dtype(dtype)?,
        ))
    }
}

/// Layer normalisation over the last dimension with the gradients of `x`, the gain and the bias:
/// the fused kernel ([`super::kernels::layer_norm`]) on the CPU, primitive ops elsewhere.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    match super::kernels::layer_norm(x, weight, bias, eps)? {
        Some(y) => Ok(y),
        None => super::kernels::layer_norm_ops(x, weight, bias, eps),
    }
}

/// Softmax over `dim`: the fused kernel over the last dimension on the CPU
/// ([`super::kernels::softmax_last_dim`]), else from primitive ops (the max is a constant
/// shift, detached).
pub fn softmax(x: &Tensor, dim: D) -> Result<Tensor> {
    if x.rank() > 0
        && candle_core::shape::Dim::to_index(&dim, x.shape(), "softmax")? + 1 == x.rank()
    {
        if let Some(y) = super::kernels::softmax_last_dim(x)? {
            return Ok(y);
        }
    }
    let m = x.max_keepdim(dim)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(dim)?)
}

/// Log-softmax over `dim`, from primitive ops.
pub fn log_softmax(x: &Tensor, dim: D) -> Result<Tensor> {
    let m = x.max_keepdim(dim)?.detach();
    let s = x.broadcast_sub(&m)?;
    s.broadcast_sub(&s.exp()?.sum_keepdim(dim)?.log()?)
}

/// `LayerNorm` with HF's parameter names `weight` and `bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(LayerNorm { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// Linear followed by LayerNorm (`Linear(a→b) + LN`), the GF / MF / embedding shape.
#[derive(Debug, Clone)]
pub struct LinearLn {
    lin: Linear,
    ln: LayerNorm,
}

impl LinearLn {
    pub fn new(vb: VarBuilder, din: usize, dout: usize, eps: f64) -> Result<Self> {
        Ok(LinearLn {
            lin: linear(din, dout, vb.pp("linear"))?,
            ln: LayerNorm::new(vb.pp("layer_norm"), dout, eps)?,
        })
    }
}

impl Module for LinearLn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.ln.forward(&self.lin.forward(x)?)
    }
}

/// Multi-head attention, HF names (`query`, `key`, `value`; output projection separate); dropout
/// on the attention probabilities (BERT's `attention_probs_dropout_prob`).
#[derive(Debug, Clone)]
pub struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    heads: usize,
    head_dim: usize,
    dropout: Dropout,
}

impl Attention {
    pub fn new(
        vb: VarBuilder,
        hidden: usize,
        heads: usize,
        kv_dim: usize,
        dropout: &Dropout,
    ) -> Result<Self> {
        if heads == 0 || !hidden.is_multiple_of(heads) {
            candle_core::bail!("attention: hidden {hidden} is not divisible by {heads} heads");
        }
        Ok(Attention {
            query: bert_linear(hidden, hidden, vb.pp("query"))?,
            key: bert_linear(kv_dim, hidden, vb.pp("key"))?,
            value: bert_linear(kv_dim, hidden, vb.pp("value"))?,
            heads,
            head_dim: hidden / heads,
            dropout: dropout.clone(),
        })
    }

    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        x.reshape((b, n, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `q: [b, nq, h]`, `kv: [b, nk, d]`; `bias`: additive logits broadcastable to
    /// `[b, heads, nq, nk]` (a key mask is `0` / `-1e4`, a graph bias real values).
    /// Returns `[b, nq, h]`.
    pub fn forward(&self, q: &Tensor, kv: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        self.forward_keyed(q, &self.keys_values(kv)?, bias)
    }

    /// The keys and values of `kv: [b, nk, d]` (`[b, nk, 2h]`: each key row, then its value
    /// row): what [`Attention::forward_keyed`] reads, so that a sequence attended to by many
    /// queries (an episode's instruction) is projected once.
    pub fn keys_values(&self, kv: &Tensor) -> Result<Keys> {
        let kv = Tensor::cat(&[self.key.forward(kv)?, self.value.forward(kv)?], D::Minus1)?;
        Ok(Keys { kv })
    }

    /// [`Attention::forward`] on keys and values from [`Attention::keys_values`]: the fused
    /// kernel ([`super::kernels::attention`]) on the CPU, else candle's ops
    /// ([`Attention::attend_ops`]); attention dropout's mask is drawn the same way for both.
    pub fn forward_keyed(&self, q: &Tensor, keys: &Keys, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, nq, _) = q.dims3()?;
        let nk = keys.kv.dim(1)?;
        let q = self.query.forward(q)?;
        let drop = self
            .dropout
            .mask((b, self.heads, nq, nk), q.dtype(), q.device())?;
        let scale = self.scale() as f32;
        match super::kernels::attention(&q, &keys.kv, bias, drop.clone(), self.heads, scale)? {
            Some(y) => Ok(y),
            None => self.attend_ops(&q, keys, bias, drop.as_ref()),
        }
    }

    /// The logits' scale, `1 / √(head width)`.
    fn scale(&self) -> f64 {
        1.0 / (self.head_dim as f64).sqrt()
    }

    /// The attention of projected queries `q: [b, nq, h]` from candle's ops (the fused
    /// kernel's reference, and the form for other dtypes and devices).
    fn attend_ops(
        &self,
        q: &Tensor,
        keys: &Keys,
        bias: Option<&Tensor>,
        drop: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, nq, h) = q.dims3()?;
        let qh = self.split(q)?;
        let kh = self.split(&keys.kv.narrow(D::Minus1, 0, h)?)?;
        let vh = self.split(&keys.kv.narrow(D::Minus1, h, h)?)?;
        let mut logits = (qh.matmul(&kh.t()?)? * self.scale())?;
        if let Some(bias) = bias {
            logits = logits.broadcast_add(bias)?;
        }
        let mut att = softmax(&logits, D::Minus1)?;
        if let Some(m) = drop {
            att = att.mul(m)?;
        }
        att.matmul(&vh)?
            .transpose(1, 2)?
            .reshape((b, nq, self.heads * self.head_dim))
    }
}

/// An attention layer's keys and values of one key sequence, `[b, nk, 2h]` (each key row,
/// then its value row).
#[derive(Debug, Clone)]
pub struct Keys {
    kv: Tensor,
}

impl Keys {
    /// Several key sequences (each of batch 1) as one batch, each padded with zero rows to
    /// `len` keys (the caller's key mask keeps them out); one unpadded sequence is itself.
    pub fn batch(items: &[&Keys], len: usize) -> Result<Keys> {
        let rows = items
            .iter()
            .map(|k| {
                let (b, nk, _) = k.kv.dims3()?;
                if b != 1 || nk > len {
                    candle_core::bail!("keys: a batch item of {b} × {nk} keys, padded to {len}");
                }
                k.kv.pad_with_zeros(1, 0, len - nk)
            })
            .collect::<Result<Vec<_>>>()?;
        if rows.is_empty() {
            candle_core::bail!("keys: an empty batch");
        }
        Ok(Keys {
            kv: Tensor::cat(&rows, 0)?,
        })
    }
}

/// Attention + output dense + dropout + residual LayerNorm (`attention.self` /
/// `attention.output`, BERT's `BertSelfOutput`).
#[derive(Debug, Clone)]
pub struct AttentionBlock {
    attn: Attention,
    dense: Linear,
    ln: LayerNorm,
    dropout: Dropout,
}

impl AttentionBlock {
    pub fn new(
        vb: VarBuilder,
        hidden: usize,
        heads: usize,
        kv_dim: usize,
        eps: f64,
        dropout: &Dropout,
    ) -> Result<Self> {
        Ok(AttentionBlock {
            attn: Attention::new(vb.pp("self"), hidden, heads, kv_dim, dropout)?,
            dense: bert_linear(hidden, hidden, vb.pp("output").pp("dense"))?,
            ln: LayerNorm::new(vb.pp("output").pp("LayerNorm"), hidden, eps)?,
            dropout: dropout.clone(),
        })
    }

    pub fn forward(&self, x: &Tensor, kv: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        self.forward_keyed(x, &self.attn.keys_values(kv)?, bias)
    }

    /// [`AttentionBlock::forward`] on keys and values from [`Attention::keys_values`].
    pub fn forward_keyed(&self, x: &Tensor, keys: &Keys, bias: Option<&Tensor>) -> Result<Tensor> {
        let a = self
            .dense
            .forward(&self.attn.forward_keyed(x, keys, bias)?)?;
        self.ln.forward(&(self.dropout.apply(&a)? + x)?)
    }
}

/// The feed-forward block (`intermediate.dense`, GELU, `output.dense`, dropout, residual
/// LayerNorm; BERT's `BertIntermediate` + `BertOutput`).
#[derive(Debug, Clone)]
pub struct FeedForward {
    up: Linear,
    down: Linear,
    ln: LayerNorm,
    dropout: Dropout,
}

impl FeedForward {
    pub fn new(
        vb: VarBuilder,
        hidden: usize,
        ffn: usize,
        eps: f64,
        dropout: &Dropout,
    ) -> Result<Self> {
        Ok(FeedForward {
            up: bert_linear(hidden, ffn, vb.pp("intermediate").pp("dense"))?,
            down: bert_linear(ffn, hidden, vb.pp("output").pp("dense"))?,
            ln: LayerNorm::new(vb.pp("output").pp("LayerNorm"), hidden, eps)?,
            dropout: dropout.clone(),
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self
            .down
            .forward(&super::kernels::gelu_erf(&self.up.forward(x)?)?)?;
        self.ln.forward(&(self.dropout.apply(&h)? + x)?)
    }
}

/// A BERT encoder layer (self-attention + FFN), HF key layout.
#[derive(Debug, Clone)]
pub struct BertLayer {
    attention: AttentionBlock,
    ffn: FeedForward,
}

impl BertLayer {
    pub fn new(
        vb: VarBuilder,
        hidden: usize,
        heads: usize,
        ffn: usize,
        eps: f64,
        dropout: &Dropout,
    ) -> Result<Self> {
        Ok(BertLayer {
            attention: AttentionBlock::new(
                vb.pp("attention"),
                hidden,
                heads,
                hidden,
                eps,
                dropout,
            )?,
            ffn: FeedForward::new(vb.clone(), hidden, ffn, eps, dropout)?,
        })
    }

    /// `x: [b, n, h]`, `mask`: additive `[b, 1, 1, n]`.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        self.ffn.forward(&self.attention.forward(x, x, mask)?)
    }
}

/// A cross-modal layer (LXMERT / DUET style): cross-attention to the text, self-attention with
/// an optional additive bias (the graph-aware bias of TCMT), FFN.
#[derive(Debug, Clone)]
pub struct CrossModalLayer {
    cross: AttentionBlock,
    self_attn: AttentionBlock,
    ffn: FeedForward,
}

impl CrossModalLayer {
    pub fn new(
        vb: VarBuilder,
        hidden: usize,
        heads: usize,
        ffn: usize,
        eps: f64,
        dropout: &Dropout,
    ) -> Result<Self> {
        Ok(CrossModalLayer {
            cross: AttentionBlock::new(
                vb.pp("cross_attention"),
                hidden,
                heads,
                hidden,
                eps,
                dropout,
            )?,
            self_attn: AttentionBlock::new(
                vb.pp("attention"),
                hidden,
                heads,
                hidden,
                eps,
                dropout,
            )?,
            ffn: FeedForward::new(vb, hidden, ffn, eps, dropout)?,
        })
    }

    /// `x: [b, n, h]` visual tokens, `text: [b, l, h]`, `text_mask` additive `[b, 1, 1, l]`,
    /// `self_bias` additive, broadcastable to `[b, heads, n, n]`.
    pub fn forward(
        &self,
        x: &Tensor,
        text: &Tensor,
        text_mask: Option<&Tensor>,
        self_bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.forward_keyed(x, &self.text_keys(text)?, text_mask, self_bias)
    }

    /// The cross-attention's keys and values of `text: [b, l, h]`.
    pub fn text_keys(&self, text: &Tensor) -> Result<Keys> {
        self.cross.attn.keys_values(text)
    }

    /// [`CrossModalLayer::forward`] on the text's keys and values from
    /// [`CrossModalLayer::text_keys`].
    pub fn forward_keyed(
        &self,
        x: &Tensor,
        text: &Keys,
        text_mask: Option<&Tensor>,
        self_bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        let x = self.cross.forward_keyed(x, text, text_mask)?;
        let x = self.self_attn.forward(&x, &x, self_bias)?;
        self.ffn.forward(&x)
    }

    /// The cross-attention block alone, `x` attending to `kv` (LXMERT shares it between the two
    /// directions: MLM's language-to-vision pass uses it with the text as `x`).
    pub fn cross_attend(
        &self,
        x: &Tensor,
        kv: &Tensor,
        kv_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.cross.forward(x, kv, kv_mask)
    }
}

/// A stack of [`CrossModalLayer`]s (TCMT's, GCMT's): the text's keys and values per layer.
pub fn stack_text_keys(layers: &[CrossModalLayer], text: &Tensor) -> Result<Vec<Keys>> {
    layers.iter().map(|l| l.text_keys(text)).collect()
}

/// `x` through a stack of [`CrossModalLayer`]s attending to `text`, on the text's keys and values
/// per layer when given ([`stack_text_keys`], computed once per episode), else projected here;
/// `name` names the stack in the error for keys of another depth.
pub fn cross_modal_stack(
    name: &str,
    layers: &[CrossModalLayer],
    x: &Tensor,
    text: &Tensor,
    text_mask: Option<&Tensor>,
    keys: Option<&[Keys]>,
    self_bias: Option<&Tensor>,
) -> Result<Tensor> {
    let own;
    let keys = match keys {
        Some(k) => k,
        None => {
            own = stack_text_keys(layers, text)?;
            &own
        }
    };
    if keys.len() != layers.len() {
        candle_core::bail!(
            "{name}: {} layers but text keys for {}",
            layers.len(),
            keys.len()
        );
    }
    let mut x = x.clone();
    for (l, k) in layers.iter().zip(keys) {
        x = l.forward_keyed(&x, k, text_mask, self_bias)?;
    }
    Ok(x)
}

/// A two-layer MLP head `Linear → ReLU → LN → Linear` (ETPNav's `ClsPrediction`).
#[derive(Debug, Clone)]
pub struct Head {
    l1: Linear,
    ln: LayerNorm,
    l2: Linear,
}

impl Head {
    pub fn new(vb: VarBuilder, din: usize, dhid: usize, dout: usize, eps: f64) -> Result<Self> {
        Ok(Head {
            l1: linear(din, dhid, vb.pp("0"))?,
            ln: LayerNorm::new(vb.pp("2"), dhid, eps)?,
            l2: linear(dhid, dout, vb.pp("3"))?,
        })
    }
}

impl Module for Head {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2
            .forward(&self.ln.forward(&self.l1.forward_relu(x)?)?)
    }
}

/// Additive attention mask `[b, 1, 1, n]` from a 0/1 mask `[b, n]` (1 = attend).
pub fn additive_mask(mask: &Tensor) -> Result<Tensor> {
    let (b, n) = mask.dims2()?;
    ((mask.to_dtype(DType::F32)? - 1.0)? * 1e4)?.reshape((b, 1, 1, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn layer_norm_and_softmax_match_candle_values() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (3, 7), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, 7, &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 7, &dev).unwrap();
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let theirs = candle_nn::ops::layer_norm(&x, &w, &b, 1e-5).unwrap();
        let d = (ours - theirs)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
        let s = softmax(&x, D::Minus1).unwrap();
        let t = candle_nn::ops::softmax_last_dim(&x).unwrap();
        let d = (s - t)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "{d}");
        let ls = log_softmax(&x, D::Minus1).unwrap().exp().unwrap();
        let t = candle_nn::ops::softmax_last_dim(&x).unwrap();
        let d = (ls - t)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "{d}");
    }

    #[test]
    fn our_layer_norm_has_gradients_where_candles_fused_one_has_none() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap();
        let w = Var::ones(6, DType::F32, &dev).unwrap();
        let b = Var::zeros(6, DType::F32, &dev).unwrap();
        let target = Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap();
        let loss = |y: Tensor| (y - &target).unwrap().sqr().unwrap().sum_all().unwrap();
        let g = loss(layer_norm(&x, &w, &b, 1e-5).unwrap())
            .backward()
            .unwrap();
        let gw = g
            .get(&w)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(gw > 0.0);
        // the trap this module exists for
        let g = loss(candle_nn::ops::layer_norm(&x, &w, &b, 1e-5).unwrap())
            .backward()
            .unwrap();
        let fused = g
            .get(&w)
            .map(|t| {
                t.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        assert_eq!(
            fused, 0.0,
            "candle's fused layer_norm now has a backward: this guard can go"
        );
    }

    #[test]
    fn our_linear_draws_what_candles_linear_draws_and_computes_the_same() {
        let dev = Device::Cpu;
        let build = |ours: bool| {
            let vm = VarMap::new();
            let vb = crate::model::init::seeded_builder(&vm, 5, DType::F32, &dev);
            let (w, b) = if ours {
                let l = linear(24, 9, vb.pp("l")).unwrap();
                (l.weight().clone(), l.bias().unwrap().clone())
            } else {
                let l = candle_nn::linear(24, 9, vb.pp("l")).unwrap();
                (l.weight().clone(), l.bias().unwrap().clone())
            };
            (w, b)
        };
        let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        let (wa, ba) = build(true);
        let (wb, bb) = build(false);
        let xa = Tensor::randn(0f32, 1.0, (2, 3, 24), &dev).unwrap();
        assert_eq!(flat(&wa), flat(&wb));
        assert_eq!(flat(&ba), flat(&bb));
        // the same input through both modules: the same bits
        let ours = Linear::new(wa.clone(), Some(ba.clone()))
            .forward(&xa)
            .unwrap();
        let theirs = candle_nn::Linear::new(wa, Some(ba)).forward(&xa).unwrap();
        assert_eq!(flat(&ours), flat(&theirs));
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let layer = CrossModalLayer::new(vb.pp("x"), 16, 4, 32, 1e-12, &Dropout::off()).unwrap();
        let bert = BertLayer::new(vb.pp("t"), 16, 4, 32, 1e-12, &Dropout::off()).unwrap();
        let head = Head::new(vb.pp("h"), 16, 16, 1, 1e-12).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 5, 16), &dev).unwrap();
        let text = bert
            .forward(&Tensor::randn(0f32, 1.0, (2, 3, 16), &dev).unwrap(), None)
            .unwrap();
        let bias = Tensor::randn(0f32, 1.0, (2, 1, 5, 5), &dev).unwrap();
        let y = layer.forward(&x, &text, None, Some(&bias)).unwrap();
        let loss = head.forward(&y).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let s = g
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s > 0.0, "{name}: zero gradient");
        }
    }

    /// The fused attention kernel gives what the op-built form gives, under a key mask and in a
    /// training pass with attention dropout, whose masks both draw in the same order.
    #[test]
    fn attention_through_the_kernel_equals_the_op_built_form() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let drop = Dropout::new(0.3);
        let attn = Attention::new(vb.pp("a"), 16, 4, 12, &drop).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 5, 16), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (2, 7, 12), &dev).unwrap();
        let mask = additive_mask(
            &Tensor::from_vec(
                vec![1f32, 1., 1., 1., 0., 0., 0., 1., 1., 1., 1., 1., 1., 0.],
                (2, 7),
                &dev,
            )
            .unwrap(),
        )
        .unwrap();
        let keys = attn.keys_values(&kv).unwrap();
        for seed in [None, Some(5u64)] {
            let run = |fused: bool| {
                let _guard = seed.map(|s| drop.train(s));
                if fused {
                    attn.forward_keyed(&x, &keys, Some(&mask)).unwrap()
                } else {
                    let q = attn.query.forward(&x).unwrap();
                    let m = drop.mask((2, 4, 5, 7), DType::F32, &dev).unwrap();
                    assert_eq!(m.is_some(), seed.is_some());
                    attn.attend_ops(&q, &keys, Some(&mask), m.as_ref()).unwrap()
                }
            };
            let d = crate::model::kernels::max_abs_diff(&run(true), &run(false));
            assert!(d < 1e-6, "dropout seed {seed:?}: {d}");
        }
    }

    /// Regression (issue 19): `hidden = 384` with `heads = 7` panicked here.
    #[test]
    fn heads_that_do_not_divide_hidden_are_an_error() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let e = Attention::new(vb.clone(), 384, 7, 384, &Dropout::off())
            .unwrap_err()
            .to_string();
        assert!(e.contains("hidden 384 is not divisible by 7 heads"), "{e}");
        assert!(Attention::new(vb.clone(), 384, 0, 384, &Dropout::off()).is_err());
        assert!(Attention::new(vb, 384, 12, 384, &Dropout::off()).is_ok());
    }
}
