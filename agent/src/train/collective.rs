//! Data-parallel training: the processes that share an optimiser step's rollouts. One process
//! ([`Local`]) is the default; with the `mpi` cargo feature, `mpirun -np R stbooster pretrain …`
//! runs R ranks ([`Mpi`], rsmpi over the system's MPI), and `--ranks R` runs R ranks as threads
//! of one process ([`Threads`], one core each, no MPI needed). Each rank rolls out the slots `b` of the
//! step's B with `b mod R = rank`, the gradients and the logged numbers are summed over the
//! ranks ([`Collective::sum_f32`], [`Collective::sum_f64`]), and every rank applies the same
//! AdamW step to the same weights; rank 0 alone writes the run directory.
//!
//! MPI's collectives abort the whole job on a communication error (its default error handler),
//! and `mpirun` ends every rank when one exits with an error or dies; checkpoints are written
//! atomically, so the last one stays intact. A rank that returns an error calls
//! [`Collective::abort`] rather than leave the others waiting in a sum.

/// The ranks of a data-parallel run.
pub trait Collective {
    /// This process's rank, from 0.
    fn rank(&self) -> usize;
    /// How many ranks share each step.
    fn size(&self) -> usize;
    /// Element-wise sum over the ranks, in place (every rank gets the sum).
    fn sum_f32(&self, buf: &mut [f32]);
    /// Element-wise sum over the ranks, in place.
    fn sum_f64(&self, buf: &mut [f64]);
    /// Waits until every rank is here.
    fn barrier(&self);
    /// Ends every rank of the job with `code` (one process: exits).
    fn abort(&self, code: i32) -> !;

    /// Rank 0 writes the run's files; the other ranks only read.
    fn writes(&self) -> bool {
        self.rank() == 0
    }

    /// Whether this rank rolls out slot `b` of a step.
    fn owns(&self, b: usize) -> bool {
        b % self.size() == self.rank()
    }
}

/// One process: every sum is the identity.
#[derive(Debug, Default, Clone, Copy)]
pub struct Local;

impl Collective for Local {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn sum_f32(&self, _: &mut [f32]) {}
    fn sum_f64(&self, _: &mut [f64]) {}
    fn barrier(&self) {}
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
}

/// The ranks of an MPI job (`mpirun -np R`), over `MPI_COMM_WORLD`.
#[cfg(feature = "mpi")]
pub struct Mpi {
    // finalises MPI when dropped, so it lives as long as the run
    _universe: mpi::environment::Universe,
    world: mpi::topology::SimpleCommunicator,
}

#[cfg(feature = "mpi")]
impl Mpi {
    /// Initialises MPI (once per process); `None` when it was already initialised.
    pub fn init() -> Option<Mpi> {
        let universe = mpi::initialize()?;
        let world = universe.world();
        Some(Mpi {
            _universe: universe,
            world,
        })
    }
}

#[cfg(feature = "mpi")]
impl Collective for Mpi {
    fn rank(&self) -> usize {
        use mpi::traits::Communicator;
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        use mpi::traits::Communicator;
        self.world.size() as usize
    }
    fn sum_f32(&self, buf: &mut [f32]) {
        use mpi::collective::SystemOperation;
        use mpi::traits::CommunicatorCollectives;
        let send = buf.to_vec();
        self.world
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
    }
    fn sum_f64(&self, buf: &mut [f64]) {
        use mpi::collective::SystemOperation;
        use mpi::traits::CommunicatorCollectives;
        let send = buf.to_vec();
        self.world
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
    }
    fn barrier(&self) {
        use mpi::traits::CommunicatorCollectives;
        self.world.barrier();
    }
    fn abort(&self, code: i32) -> ! {
        use mpi::traits::Communicator;
        self.world.abort(code)
    }
}

/// The ranks of a data-parallel run as threads of one process (`pretrain --ranks R`): each
/// thread runs what an MPI rank runs, with its own model, optimiser state and simulator, in its
/// own one-thread pool. A sum adds the ranks' buffers in rank order (r = 0, 1, …), so it gives
/// the same bits on every rank and, for 2 ranks, the bits of MPI's sum (`a + b`).
pub struct Threads {
    rank: usize,
    group: std::sync::Arc<Group>,
}

struct Group {
    size: usize,
    barrier: std::sync::Barrier,
    f32s: std::sync::RwLock<Vec<Vec<f32>>>,
    f64s: std::sync::RwLock<Vec<Vec<f64>>>,
}

impl Threads {
    /// The `size` ranks of one group, rank 0 first (`size` ≥ 1).
    pub fn group(size: usize) -> Vec<Threads> {
        let size = size.max(1);
        let group = std::sync::Arc::new(Group {
            size,
            barrier: std::sync::Barrier::new(size),
            f32s: std::sync::RwLock::new(vec![vec![]; size]),
            f64s: std::sync::RwLock::new(vec![vec![]; size]),
        });
        (0..size)
            .map(|rank| Threads {
                rank,
                group: group.clone(),
            })
            .collect()
    }

    /// Every rank leaves its buffer in `parts[rank]`; once all have, each adds them in rank
    /// order into its own; the second wait keeps a buffer until every rank has read it.
    fn sum<T: Copy + std::ops::Add<Output = T>>(
        &self,
        parts: &std::sync::RwLock<Vec<Vec<T>>>,
        buf: &mut [T],
    ) {
        {
            let mut w = parts.write().unwrap_or_else(|e| e.into_inner());
            w[self.rank].clear();
            w[self.rank].extend_from_slice(buf);
        }
        self.group.barrier.wait();
        {
            let r = parts.read().unwrap_or_else(|e| e.into_inner());
            if let Some(p) = r.iter().find(|p| p.len() != buf.len()) {
                eprintln!(
                    "error: rank {} sums {} numbers where another rank sums {} (the ranks left step together)",
                    self.rank,
                    buf.len(),
                    p.len()
                );
                std::process::exit(70);
            }
            for (i, x) in buf.iter_mut().enumerate() {
                let mut s = r[0][i];
                for p in &r[1..] {
                    s = s + p[i];
                }
                *x = s;
            }
        }
        self.group.barrier.wait();
    }
}

impl Collective for Threads {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.group.size
    }
    fn sum_f32(&self, buf: &mut [f32]) {
        self.sum(&self.group.f32s, buf)
    }
    fn sum_f64(&self, buf: &mut [f64]) {
        self.sum(&self.group.f64s, buf)
    }
    fn barrier(&self) {
        self.group.barrier.wait();
    }
    /// Ends the process, every rank with it (the others would wait in the next sum).
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
}

/// `STBOOSTER_TEST_KILL_RANK=RANK:K`: the test hook that SIGKILLs rank RANK when it reaches the
/// sums of iteration K (to prove that a dead rank ends the job and leaves the last checkpoint
/// intact).
pub fn die_for_test(rank: usize, iteration: u64) {
    let Ok(v) = std::env::var("STBOOSTER_TEST_KILL_RANK") else {
        return;
    };
    let Some((r, k)) = v.split_once(':') else {
        return;
    };
    if r.parse::<usize>().ok() == Some(rank) && k.parse::<u64>().ok() == Some(iteration) {
        // SAFETY: kill and getpid take plain integers; the process ends here
        unsafe {
            libc::kill(libc::getpid(), libc::SIGKILL);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_process_owns_every_slot_and_its_sums_are_the_identity() {
        let c = Local;
        assert!((0..8).all(|b| c.owns(b)));
        assert!(c.writes());
        let mut v = vec![1.5f32, -2.0];
        c.sum_f32(&mut v);
        assert_eq!(v, [1.5, -2.0]);
    }

    /// Three thread ranks: every rank gets the sum, added in rank order (the bits of
    /// `(a0 + a1) + a2`), and the group can sum again at once.
    #[test]
    fn thread_ranks_sum_in_rank_order_and_every_rank_gets_it() {
        let ranks = Threads::group(3);
        let inputs = [
            vec![1.0f32, 1e8, 0.1],
            vec![2.0f32, 1.0, 0.2],
            vec![3.0f32, -1e8, 0.3],
        ];
        let want: Vec<f32> = (0..3)
            .map(|i| (inputs[0][i] + inputs[1][i]) + inputs[2][i])
            .collect();
        let got: Vec<(Vec<f32>, Vec<f64>)> = std::thread::scope(|s| {
            let hs: Vec<_> = ranks
                .iter()
                .zip(&inputs)
                .map(|(c, x)| {
                    s.spawn(move || {
                        let mut v = x.clone();
                        c.sum_f32(&mut v);
                        let mut w = vec![c.rank() as f64; 2];
                        c.sum_f64(&mut w);
                        c.barrier();
                        (v, w)
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (r, (v, w)) in got.iter().enumerate() {
            assert_eq!(v, &want, "rank {r}");
            assert_eq!(w, &[3.0, 3.0], "rank {r}");
        }
        assert!(ranks[0].writes() && !ranks[1].writes() && ranks[2].owns(5));
    }

    /// Two ranks split a step's slots between them, each slot once.
    #[test]
    fn the_ranks_split_the_slots_once_each() {
        struct Rank(usize);
        impl Collective for Rank {
            fn rank(&self) -> usize {
                self.0
            }
            fn size(&self) -> usize {
                2
            }
            fn sum_f32(&self, _: &mut [f32]) {}
            fn sum_f64(&self, _: &mut [f64]) {}
            fn barrier(&self) {}
            fn abort(&self, code: i32) -> ! {
                std::process::exit(code)
            }
        }
        for b in 0..8 {
            assert_eq!(Rank(0).owns(b) as u8 + Rank(1).owns(b) as u8, 1, "slot {b}");
        }
        assert!(Rank(0).writes() && !Rank(1).writes());
    }
}
