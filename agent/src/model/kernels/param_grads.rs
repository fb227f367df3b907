//! The parameters' gradients handed straight from the kernels' backward to the gradient store,
//! around candle's summation (issue 17).
//!
//! candle's backward adds every gradient an op gives it to the store's entry for that input,
//! and an absent entry starts as a fresh zero tensor (`GradStore::or_insert`): so each
//! parameter's gradient costs a memset and an add over the parameter's size on top of the
//! product that computed it. For this model's 44 M parameters that is about 62 ms a training
//! step on the project's 2-core machine, where PyTorch takes the first gradient as it is.
//!
//! [`backward`] runs candle's backward with a side store active on this thread. While it is,
//! the kernels' backward gives the gradient of a *variable* weight, bias or gain to
//! [`to_side`] rather than to candle: the first one is kept as it is, and later ones for the
//! same variable (a layer used twice) are added to it in the order they come. At the end each is
//! put into candle's store, added after the entry candle holds for the same variable, if an op
//! outside these kernels gave it one. Called directly, candle's `Tensor::backward` works as
//! before: with no side store active, [`to_side`] hands every gradient back to candle.
//!
//! A linear map's weight gradient `gᵀ·x` is not computed at each use: the side store keeps each
//! use's `g` (`[m, n]`) and `x` (`[m, k]`) and computes, at the end, one product over all the
//! uses' rows stacked ([`product_to_side`]). A weight used once gets the product it got before,
//! bit for bit; one used at every decision of a rollout (the passes of an episode) gets one
//! `[n, k]` product instead of one per use plus a sum over the weight's size per use, the same
//! value up to the order of the sums over the rows. The uses' `g` and `x` stay alive until the
//! end of the backward (about the size of the forward's activations).
//!
//! A weight's first use also hands its product to a spare thread at the lowest priority, which
//! computes it while the backward leaves a core idle; at the end a finished one is taken as it
//! is ([`Ahead`]: the same product, so the same bits).
//!
//! The values are those of candle's summation, but for the sign of a zero (candle's `0 + g`
//! turns a `-0` into `+0`), for a variable that these kernels and other ops both use, the
//! order of the two sums, and for a weight used more than once, the order of the sums over its
//! uses' rows.

use std::cell::RefCell;
use std::collections::hash_map::{Entry, HashMap};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, TensorId};
use rayon::prelude::*;

/// A variable's gradient so far: the variable, the sum of the gradients given whole, and the
/// `(g, x)` of each use as a linear map's weight, whose product `gᵀ·x` is still to come.
struct Pending {
    var: Tensor,
    sum: Option<Tensor>,
    products: Vec<(Tensor, Tensor)>,
    /// The first use's product, handed to the spare thread ([`Ahead`]).
    ahead: Option<Arc<Ahead>>,
}

impl Drop for Pending {
    fn drop(&mut self) {
        // a backward that failed, or a product no longer wanted: the spare thread skips it
        if let Some(a) = &self.ahead {
            a.drop_if_queued();
        }
    }
}

impl Pending {
    /// The multiply-adds of the deferred product.
    fn flops(&self) -> usize {
        // an order for the scheduling only: a shape that is not a matrix counts as none
        let cols = |t: &Tensor| t.dims2().map_or(0, |(_, c)| c);
        let rows: usize = self
            .products
            .iter()
            .map(|(g, _)| g.dims2().map_or(0, |(r, _)| r))
            .sum();
        match self.products.first() {
            Some((g, x)) => rows * cols(g) * cols(x),
            None => 0,
        }
    }

    /// The gradient: the uses' products as one product over their rows stacked, then the
    /// gradients given whole.
    fn finish(mut self) -> Result<(Tensor, Option<Tensor>)> {
        let ahead = self.ahead.take();
        let product = match self.products.len() {
            0 => None,
            1 => {
                let (g, x) = &self.products[0];
                match ahead.and_then(|a| a.take_result()) {
                    Some(done) => Some(done?),
                    None => Some(super::product(&g.t()?, x)?),
                }
            }
            _ => {
                let (gs, xs): (Vec<&Tensor>, Vec<&Tensor>) =
                    self.products.iter().map(|(g, x)| (g, x)).unzip();
                Some(super::product(
                    &Tensor::cat(&gs, 0)?.t()?,
                    &Tensor::cat(&xs, 0)?,
                )?)
            }
        };
        let grad = match (product, self.sum.take()) {
            (Some(p), Some(s)) => Some((p + s)?),
            (p, s) => p.or(s),
        };
        Ok((self.var.clone(), grad))
    }
}

/// A weight's product `gᵀ·x` started ahead, on the spare thread, at the weight's first use in
/// a backward: most weights have one use (the pretraining pass is batched), so by the end of
/// candle's backward their products are often done. The spare thread is one thread at the
/// lowest priority (`nice` 19), so it takes only the time the backward leaves a core idle
/// (candle's own ops run on the calling thread; between them the rayon workers sleep). At
/// the end the products it has finished are used, and the others computed as before (one it
/// is still computing is not waited for); a weight with a second use drops its product (it
/// gets the stacked one). The same product on one thread: the same bits.
struct Ahead {
    state: Mutex<AheadState>,
}

enum AheadState {
    Queued(Tensor, Tensor),
    Running,
    Done(Result<Tensor>),
    Dropped,
}

impl Ahead {
    fn lock(&self) -> MutexGuard<'_, AheadState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn drop_if_queued(&self) {
        let mut st = self.lock();
        if matches!(*st, AheadState::Queued(..)) {
            *st = AheadState::Dropped;
        }
    }

    /// The product if the spare thread has finished it; `None` otherwise, and then it is
    /// computed with the others (one not started will not start now; one still running is not
    /// waited for: at the lowest priority it would finish only after the other products, while
    /// they take both cores).
    fn take_result(&self) -> Option<Result<Tensor>> {
        let mut st = self.lock();
        match std::mem::replace(&mut *st, AheadState::Dropped) {
            AheadState::Done(r) => Some(r),
            AheadState::Running => {
                *st = AheadState::Running;
                None
            }
            AheadState::Queued(..) | AheadState::Dropped => None,
        }
    }

    /// The spare thread's side: computes the product unless it was taken back or dropped.
    fn run(&self) {
        let (g, x) = {
            let mut st = self.lock();
            match std::mem::replace(&mut *st, AheadState::Running) {
                AheadState::Queued(g, x) => (g, x),
                other => {
                    *st = other;
                    return;
                }
            }
        };
        let r = g.t().and_then(|gt| super::product_on(&gt, &x, true));
        *self.lock() = AheadState::Done(r);
    }
}

/// The spare thread's queue of products.
struct Spare {
    queue: Mutex<VecDeque<Arc<Ahead>>>,
    ready: Condvar,
}

/// The spare thread, started at the first product handed to it; `None` where there is no
/// second core to use (one rayon thread) or the thread could not start.
fn spare() -> Option<&'static Spare> {
    static SPARE: OnceLock<Option<Spare>> = OnceLock::new();
    SPARE
        .get_or_init(|| {
            if rayon::current_num_threads() < 2 {
                return None;
            }
            std::thread::Builder::new()
                .name("weight-products".into())
                .spawn(|| {
                    // Linux: `PRIO_PROCESS` with `who` 0 sets the calling thread's nice value
                    // SAFETY: a plain system call on this thread, no memory passed
                    unsafe {
                        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
                    }
                    let Some(spare) = spare() else { return };
                    loop {
                        let next = {
                            let mut q = spare.queue.lock().unwrap_or_else(|e| e.into_inner());
                            loop {
                                if let Some(a) = q.pop_front() {
                                    break a;
                                }
                                q = spare.ready.wait(q).unwrap_or_else(|e| e.into_inner());
                            }
                        };
                        next.run();
                    }
                })
                .ok()
                .map(|_| Spare {
                    queue: Mutex::new(VecDeque::new()),
                    ready: Condvar::new(),
                })
        })
        .as_ref()
}

/// Whether the weight products start ahead ([`set_spare_products`]).
static SPARE_ON: AtomicBool = AtomicBool::new(true);

/// Starts the weight products ahead on the spare thread (the default) or not: the same
/// gradients either way, for an A/B of the thread within one process (`bench-model --pairs`).
pub fn set_spare_products(on: bool) {
    SPARE_ON.store(on, Ordering::Relaxed);
}

/// Hands `gᵀ·x` to the spare thread, if there is one and it is on.
fn start_ahead(g: &Tensor, x: &Tensor) -> Option<Arc<Ahead>> {
    if !SPARE_ON.load(Ordering::Relaxed) {
        return None;
    }
    let spare = spare()?;
    let a = Arc::new(Ahead {
        state: Mutex::new(AheadState::Queued(g.clone(), x.clone())),
    });
    spare
        .queue
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push_back(a.clone());
    spare.ready.notify_one();
    Some(a)
}

/// Each variable's gradient so far.
type Side = HashMap<TensorId, Pending>;

thread_local! {
    static SIDE: RefCell<Option<Side>> = const { RefCell::new(None) };
}

/// Puts back the side store that was active before (none, unless a backward runs inside one).
struct Restore(Option<Side>);

impl Drop for Restore {
    fn drop(&mut self) {
        let before = self.0.take();
        SIDE.with(|s| *s.borrow_mut() = before);
    }
}

/// `loss.backward()`, with the kernels' parameter gradients passed by candle's zero-and-add
/// (the module's doc): the same store of gradients.
pub fn backward(loss: &Tensor) -> Result<GradStore> {
    let before = SIDE.with(|s| s.borrow_mut().replace(Side::new()));
    let _restore = Restore(before);
    let mut grads = loss.backward()?;
    let side = SIDE.with(|s| s.borrow_mut().take()).unwrap_or_default();
    // the products are independent: run over rayon's threads, the largest first (a product's
    // bits do not depend on the threads that compute it); each variable's entry is its own
    let mut pendings: Vec<Pending> = side.into_values().collect();
    pendings.sort_by_key(|p| std::cmp::Reverse(p.flops()));
    let finished: Vec<Result<(Tensor, Option<Tensor>)>> =
        pendings.into_par_iter().map(Pending::finish).collect();
    for f in finished {
        let (var, Some(grad)) = f? else {
            continue;
        };
        let sum = match grads.get(&var) {
            Some(theirs) => (theirs + &grad)?,
            None => grad,
        };
        grads.insert(&var, sum);
    }
    Ok(grads)
}

/// The gradient `grad` of `input` (an argument of a kernel's op), as the op's backward should
/// return it to candle: `None` where it went to the active side store (`input` a variable, a
/// store active on this thread), else `Some(grad)`.
pub(crate) fn to_side(input: &Tensor, grad: Tensor) -> Result<Option<Tensor>> {
    if !input.is_variable() {
        return Ok(Some(grad));
    }
    SIDE.with(|s| {
        let mut side = s.borrow_mut();
        let Some(side) = side.as_mut() else {
            return Ok(Some(grad));
        };
        let pending = pending(side, input);
        pending.sum = Some(match pending.sum.take() {
            Some(s) => (s + grad)?,
            None => grad,
        });
        Ok(None)
    })
}

/// The gradient `gᵀ·x` of the weight `w` of a linear map `y = x·wᵀ` (`g`: `[m, n]`, the
/// gradient of `y`; `x`: `[m, k]`), as the op's backward should return it to candle: `None`
/// where it went to the active side store, its product deferred to the end of the backward and
/// stacked with the weight's other uses (the module's doc), else `Some(gᵀ·x)`.
pub(crate) fn product_to_side(w: &Tensor, g: Tensor, x: Tensor) -> Result<Option<Tensor>> {
    if w.is_variable() {
        let kept = SIDE.with(|s| {
            let mut side = s.borrow_mut();
            let Some(side) = side.as_mut() else {
                return false;
            };
            let p = pending(side, w);
            p.products.push((g.clone(), x.clone()));
            match p.products.len() {
                1 => p.ahead = start_ahead(&g, &x),
                2 => {
                    if let Some(a) = p.ahead.take() {
                        a.drop_if_queued();
                    }
                }
                _ => {}
            }
            true
        });
        if kept {
            return Ok(None);
        }
    }
    Ok(Some(super::product(&g.t()?, &x)?))
}

/// `var`'s entry in `side`, empty at first.
fn pending<'a>(side: &'a mut Side, var: &Tensor) -> &'a mut Pending {
    match side.entry(var.id()) {
        Entry::Occupied(e) => e.into_mut(),
        Entry::Vacant(e) => e.insert(Pending {
            var: var.clone(),
            sum: None,
            products: vec![],
            ahead: None,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::super::{layer_norm, linear, linear_relu, max_abs_diff};
    use super::*;
    use candle_core::{Device, Var};

    /// A loss that uses one linear map twice, a LayerNorm, a bias-and-ReLU product, and the
    /// same weight once more through a candle op outside the kernels.
    fn loss(x: &Tensor, w: &Var, b: &Var, g: &Var, beta: &Var) -> Tensor {
        let y = linear(x, w, Some(b)).unwrap();
        let y = layer_norm(&y, g, beta, 1e-5).unwrap().unwrap();
        let y2 = linear_relu(&y, w, b).unwrap();
        let y3 = y2.matmul(&w.as_tensor().t().unwrap()).unwrap();
        (y3.sqr().unwrap().sum_all().unwrap() + y.sum_all().unwrap()).unwrap()
    }

    #[test]
    fn the_side_store_gives_candles_gradients_and_is_gone_afterwards() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 6), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.3, (6, 6), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.3, 6, &dev).unwrap()).unwrap();
        let g = Var::from_tensor(&Tensor::randn(1f32, 0.1, 6, &dev).unwrap()).unwrap();
        let beta = Var::from_tensor(&Tensor::randn(0f32, 0.1, 6, &dev).unwrap()).unwrap();
        let l = loss(&x, &w, &b, &g, &beta);
        let theirs = l.backward().unwrap();
        let ours = backward(&l).unwrap();
        for (name, v) in [
            ("x", &x),
            ("w", &w),
            ("b", &b),
            ("gain", &g),
            ("beta", &beta),
        ] {
            let (a, t) = (ours.get(v).unwrap(), theirs.get(v).unwrap());
            // the weight's three uses are summed in another order: within rounding
            let tol = if name == "w" { 1e-5 } else { 0.0 };
            assert!(max_abs_diff(a, t) <= tol, "{name}: {}", max_abs_diff(a, t));
        }
        SIDE.with(|s| assert!(s.borrow().is_none()));
        // without the wrapper, the kernels hand every gradient to candle as before
        let again = l.backward().unwrap();
        assert_eq!(
            max_abs_diff(again.get(&w).unwrap(), theirs.get(&w).unwrap()),
            0.0
        );
    }

    /// A weight used at several decisions (three uses of 3, 7 and 1 rows) gets one product over
    /// the uses' rows stacked: candle's sum of the three products up to rounding; a weight used
    /// once gets the product it got before, bit for bit.
    #[test]
    fn a_weight_used_several_times_gets_one_product_of_its_uses_rows() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.3, (6, 5), &dev).unwrap()).unwrap();
        let once = Var::from_tensor(&Tensor::randn(0f32, 0.3, (4, 6), &dev).unwrap()).unwrap();
        let mut l = Tensor::zeros((), candle_core::DType::F32, &dev).unwrap();
        for (i, rows) in [3usize, 7, 1].into_iter().enumerate() {
            let x = Tensor::randn(0f32, 1.0, (rows, 5), &dev).unwrap();
            let y = linear(&x, &w, None).unwrap();
            let y = if i == 1 {
                linear(&y, &once, None).unwrap()
            } else {
                y
            };
            l = (l + (y.sqr().unwrap().sum_all().unwrap() * (i + 1) as f64).unwrap()).unwrap();
        }
        let theirs = l.backward().unwrap();
        let ours = backward(&l).unwrap();
        let d = max_abs_diff(ours.get(&w).unwrap(), theirs.get(&w).unwrap());
        assert!(d <= 1e-5, "the stacked product: {d}");
        assert_eq!(
            max_abs_diff(ours.get(&once).unwrap(), theirs.get(&once).unwrap()),
            0.0,
            "one use, the same product"
        );
        SIDE.with(|s| assert!(s.borrow().is_none()));
    }

    /// A product started ahead gives the deferred product's bits when it is done, and none
    /// (so the product is computed at the end) when it was taken back before it started or
    /// is still running; a dropped one is never computed.
    #[test]
    fn a_product_started_ahead_is_used_only_once_done() {
        let dev = Device::Cpu;
        let g = Tensor::randn(0f32, 1.0, (847, 96), &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (847, 40), &dev).unwrap();
        let want = super::super::product(&g.t().unwrap(), &x).unwrap();
        let ahead = |state| Ahead {
            state: Mutex::new(state),
        };
        let done = ahead(AheadState::Queued(g.clone(), x.clone()));
        done.run();
        let got = done.take_result().unwrap().unwrap();
        assert_eq!(max_abs_diff(&got, &want), 0.0);
        let taken = ahead(AheadState::Queued(g.clone(), x.clone()));
        assert!(taken.take_result().is_none());
        taken.run();
        assert!(
            matches!(*taken.lock(), AheadState::Dropped),
            "not computed once taken"
        );
        let running = ahead(AheadState::Running);
        assert!(running.take_result().is_none());
        assert!(matches!(*running.lock(), AheadState::Running));
        let dropped = ahead(AheadState::Queued(g, x));
        dropped.drop_if_queued();
        dropped.run();
        assert!(matches!(*dropped.lock(), AheadState::Dropped));
    }

    /// An op whose backward candle refuses (it has none).
    struct NoBackward;

    impl candle_core::CustomOp1 for NoBackward {
        fn name(&self) -> &'static str {
            "no-backward"
        }

        fn cpu_fwd(
            &self,
            s: &candle_core::CpuStorage,
            l: &candle_core::Layout,
        ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
            Ok((s.clone(), l.shape().clone()))
        }
    }

    #[test]
    fn a_failed_backward_leaves_no_side_store_active() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::ones((2, 3), candle_core::DType::F32, &dev).unwrap())
            .unwrap();
        let x = Tensor::ones((4, 3), candle_core::DType::F32, &dev).unwrap();
        let y = linear(&x, &w, None).unwrap().apply_op1(NoBackward).unwrap();
        let err = backward(&y.sum_all().unwrap()).unwrap_err().to_string();
        assert!(err.contains("no-backward"), "{err}");
        SIDE.with(|s| assert!(s.borrow().is_none()));
    }
}
