//! Data-parallel training: the processes that share an optimiser step's rollouts. One process
//! ([`Local`]) is the default; with the `mpi` cargo feature, `mpirun -np R stbooster pretrain …`
//! runs R ranks ([`Mpi`], rsmpi over the system's MPI). Each rank rolls out the slots `b` of the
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
