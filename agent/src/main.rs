//! `stbooster`: the command-line front end. A thin `main` around `run() -> Result<ExitCode>`:
//! the arguments parsed here, each command's body in `cli/`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

mod cli;

use cli::{bench, eval, regress, scenes, train};

#[derive(Parser, Debug)]
#[command(
    name = "stbooster",
    version,
    about = "ST-Booster: vision-and-language navigation in continuous environments"
)]
struct Cli {
    /// Log filter (also RUST_LOG), e.g. `info`, `debug`, `stbooster=debug`.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Procedural houses and episodes.
    #[command(subcommand)]
    Scenes(scenes::ScenesCommand),
    /// Render what the agent sees at an episode's start: 12 views, depth, a stitched panorama,
    /// and a top-down picture of the house.
    Panorama(scenes::PanoramaArgs),
    /// Check config files (typed; unknown keys rejected).
    Validate {
        #[arg(required = true)]
        configs: Vec<PathBuf>,
    },
    /// Measure render, step, bridge and geodesic costs (docs/PERFORMANCE.md).
    Bench(bench::BenchArgs),
    /// Measure the model: encoders, one decision (both stages), one training step.
    BenchModel(bench::BenchModelArgs),
    /// Run evaluation episodes: metrics.json, episodes.jsonl (resumable).
    Eval(eval::EvalArgs),
    /// Join the shard directories of one `eval --shard` run into one run directory.
    Merge(eval::MergeArgs),
    /// Run a regression suite against its golden metrics; non-zero exit on a regression.
    Regress(regress::RegressArgs),
    /// Write a checkpoint of the untrained model (pretrained encoders, freshly initialised
    /// ST-Booster): the starting point of training, and a way to exercise the full loop.
    InitCheckpoint {
        /// Config file (default: configs/cpu.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the waypoint predictor and the depth encoder on the train houses' viewpoint graphs
    /// (CWP targets); reports the matched fraction of ground-truth neighbours on val_unseen.
    TrainWaypoints(train::TrainArgs),
    /// Offline pretraining (MLM, HSAP, GAHP) on cached teacher-forced rollouts of train episodes.
    Pretrain(train::TrainArgs),
    /// Online fine-tuning in the simulator: HSAP against the teacher, teacher → student forcing.
    Finetune(train::TrainArgs),
    /// The grounding probe: how much a checkpoint's policy reads the instruction, on
    /// teacher-forced rollouts of a split under its own and another path's instruction.
    ProbeInstruction(train::ProbeArgs),
    /// Write a compact checkpoint for shipping: F16, without the parts equal to the pretrained
    /// encoder files they were loaded from (a frozen text encoder).
    ExportCheckpoint {
        /// Config file (default: configs/cpu.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// A model or training checkpoint of that config.
        #[arg(long)]
        from: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Average the weights of several checkpoints of one config (their uniform mean, variable by
    /// variable): a run's last stops, to smooth the swings between them. Writes a full F32
    /// model checkpoint (`export-checkpoint` makes it compact).
    AverageCheckpoints {
        /// Config file (default: configs/cpu.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The checkpoints, model or training ones of that config (two or more).
        #[arg(long = "from", num_args = 2.., required = true)]
        from: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Redraw a training run's plots (`DIR/plots/*.png`) from its `train.jsonl` (a run that was
    /// stopped draws none itself).
    Plot {
        #[arg(long)]
        run: PathBuf,
    },
    /// (internal) One evaluation worker: its job (the resolved config) and then episode ids on
    /// stdin, records on the pipe that was its stdout (taken over at start; fd 1 then goes to
    /// stderr).
    #[command(hide = true)]
    EvalWorker,
}

/// glibc's allocator gives large freed buffers back to the kernel at once (an `mmap` per buffer
/// above 128 KiB, until its threshold adapts, and a trim of the heap's top above 128 KiB free),
/// so every one of the model's large tensors (weight gradients summed in the backward,
/// activations, their copies) costs fresh pages that the kernel faults in and zeroes. Keeping
/// freed memory in the process made a pretraining step ≈ 3.5% faster, and `bench-model`'s
/// training step, which also trains the text encoder (a 47 MB word-embedding gradient), 1.1–1.4×
/// (docs/PERFORMANCE.md); the price is a resident size that stays at its peak. Skipped where the user tunes glibc's
/// allocator themselves (`GLIBC_TUNABLES`).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        // SAFETY: mallopt only changes the allocator's parameters; called before any thread
        // is started. Buffers up to 1 GiB come from the heap (the text encoder's word-embedding
        // gradient is 47 MB), up to 2 GiB of it may stay free, and the heap grows 256 MiB at
        // a time (address space: pages are faulted in only when used).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_TOP_PAD, 256 << 20);
        }
    }
}

/// numpy's OpenBLAS (the embedded interpreter's) starts a pool of BLAS threads from whichever
/// thread first imports numpy, and joins them in a library destructor at exit. With `--ranks`
/// that thread is a rank's, gone by then, and the pool's exit raced it: 2 of 25 runs of
/// `pretrain --ranks 2` on a loaded machine ended in glibc's "double free or corruption" as a
/// BLAS thread freed its thread-specific data in `blas_shutdown`, after the files were written
/// (gdb); with one BLAS thread, none of 40. The bridge does no linear algebra worth a thread (array
/// copies, 4×4 poses), so OpenBLAS gets one thread, no pool, unless the user sets its count.
fn one_blas_thread() {
    if std::env::var_os("OPENBLAS_NUM_THREADS").is_none() {
        // before any thread of this process exists, so nothing reads the environment meanwhile
        std::env::set_var("OPENBLAS_NUM_THREADS", "1");
    }
}

/// candle 0.11 runs each element-wise map over 64 Ki elements or more on its own "barrier
/// pool" (`CANDLE_NUM_THREADS` − 1 threads beside the caller, default: the rayon count), whose
/// threads spin for 25 000 rounds after every such map before they sleep. On 2 cores that spin
/// takes a core from the rayon pool that `gemm` and this crate's kernels run on, between every
/// product and the map after it: with the pool, `bench-model`'s training step took 1.56× and
/// the text encoder 1.32× their time without it, in the same interleaved rounds
/// (docs/PERFORMANCE.md, session 26). The maps this model still leaves to candle are small
/// beside its products, so they run on the calling thread alone: `CANDLE_NUM_THREADS=1`, no
/// pool thread, unless the user sets the count. The values are the same either way (each
/// element is computed alone; the pool only splits the range).
fn no_elementwise_pool() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // before any thread of this process exists, so nothing reads the environment meanwhile
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// The stack of the pool's threads, which run the command: candle's backward walks the graph
/// recursively, and a long rollout's graph is deep, so as much as the main thread's 8 MiB
/// default and more (address space; pages are touched only when used).
const POOL_STACK: usize = 64 << 20;

/// Runs `f` on a thread of its own rayon pool (`RAYON_NUM_THREADS` threads, by default one
/// per core, as rayon's global pool), so that every parallel region of the model (a matrix
/// product split over the threads, the kernels' `par_iter`s) starts from a thread of the pool.
/// From the main thread, outside the pool, each such region injects its work and the caller
/// sleeps until a worker has finished it: two thread wake-ups per region, on the critical path,
/// thousands of times per pretraining iteration. From a thread of the pool the caller runs its
/// own half and finds the other already stolen or runs it too. Measured in one process against
/// the same calls from outside the pool (docs/PERFORMANCE.md, session 30): the text encoder
/// 0.941 of its time, the pretraining iteration's backward 0.938; the same values (a product's
/// or a kernel's bits do not depend on the threads). Where the pool cannot start, `f` runs
/// here.
fn on_a_pool_thread<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    match rayon::ThreadPoolBuilder::new()
        .stack_size(POOL_STACK)
        .thread_name(|i| format!("stbooster-{i}"))
        .build()
    {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

fn main() -> ExitCode {
    keep_freed_memory();
    one_blas_thread();
    no_elementwise_pool();
    let cli = Cli::parse();
    let filter = std::env::var("RUST_LOG").unwrap_or_else(|_| cli.log.clone());
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    match on_a_pool_thread(move || run(cli)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", cli::error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Scenes(scenes::ScenesCommand::Generate(a)) => scenes::scenes_generate(a),
        Command::Panorama(a) => scenes::panorama(a),
        Command::Validate { configs } => cli::validate(&configs),
        Command::Bench(a) => bench::bench(a),
        Command::BenchModel(a) => bench::bench_models(a),
        Command::Eval(a) => eval::eval(a),
        Command::Merge(a) => eval::merge(a),
        Command::EvalWorker => eval::eval_worker(),
        Command::Regress(a) => regress::regress(a),
        Command::InitCheckpoint { config, out } => train::init_checkpoint(config, &out),
        Command::ExportCheckpoint { config, from, out } => {
            train::export_checkpoint(config, &from, &out)
        }
        Command::AverageCheckpoints { config, from, out } => {
            train::average_checkpoints(config, &from, &out)
        }
        Command::Plot { run } => train::plot(&run),
        Command::TrainWaypoints(a) => train::train_waypoints(a),
        Command::Pretrain(a) => train::pretrain(a),
        Command::Finetune(a) => train::finetune(a),
        Command::ProbeInstruction(a) => train::probe_instruction(a),
    }
}
