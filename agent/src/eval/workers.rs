//! Parallel evaluation (`stbooster eval --workers N`): N worker processes, each embedding its own
//! Python and simulator (`stbooster eval-worker`), fed episode ids on stdin and answering one
//! JSON record per line on the pipe that was its stdout. The worker takes that pipe for itself
//! before anything else runs ([`protocol_output`]) and points its fd 1 at stderr, so whatever a
//! backend prints (Magnum's `Renderer: …`, a stray `print`) goes to the log, never into the
//! protocol. A worker that crashes (a segfault, a SIGKILL, an exit) or
//! hangs past the timeout is killed and restarted; its episode is retried once, then recorded
//! with its error, and the run goes on.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::record::EpisodeRecord;

/// What stops a parallel evaluation (an episode's own failure is recorded, not this).
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// Setting up the worker protocol or a worker's pipes (`doing` says which).
    #[error("{doing}: {source}")]
    Io {
        doing: String,
        #[source]
        source: std::io::Error,
    },
    /// A worker's first line was not `ready`.
    #[error("worker slot {slot}: the worker said {line:?} instead of `ready`")]
    NotReady { slot: usize, line: String },
    /// A worker said nothing within the start-up time.
    #[error("worker slot {slot}: the worker did not start within {seconds} s")]
    Startup { slot: usize, seconds: u64 },
}

type Result<T, E = WorkerError> = std::result::Result<T, E>;

fn io(doing: impl Into<String>) -> impl FnOnce(std::io::Error) -> WorkerError {
    let doing = doing.into();
    move |source| WorkerError::Io { doing, source }
}

/// The worker's side of the protocol: takes the process's stdout (the pipe to the parent) as
/// the protocol's own file descriptor and points fd 1 at stderr, so that nothing printed later,
/// by Rust, by Python or by a C library, can reach the parent as a record. Call it first thing,
/// before Python is initialised.
pub fn protocol_output() -> Result<std::fs::File> {
    use std::os::fd::AsFd;
    let stdout = std::io::stdout();
    let mut lock = stdout.lock();
    lock.flush().map_err(io("flushing stdout"))?;
    // a duplicate at fd >= 3, close-on-exec: a subprocess the backend starts does not get it
    let proto = lock
        .as_fd()
        .try_clone_to_owned()
        .map_err(io("duplicating stdout for the worker protocol"))?;
    // SAFETY: dup2 takes two plain descriptor numbers; fds 1 and 2 are this process's standard
    // streams and stay open, and fd 1's Rust handle (`lock`) is flushed and held meanwhile.
    if unsafe { libc::dup2(libc::STDERR_FILENO, libc::STDOUT_FILENO) } < 0 {
        return Err(io("pointing stdout at stderr in the worker")(
            std::io::Error::last_os_error(),
        ));
    }
    drop(lock);
    Ok(std::fs::File::from(proto))
}

/// A worker dies with the evaluation that started it, however that one ends (SIGKILL, the OOM
/// killer): on Linux the kernel sends it SIGKILL when its parent thread exits
/// (`PR_SET_PDEATHSIG`), and a worker whose parent died before that was set exits at once.
/// Elsewhere a worker notices at its next read of the closed stdin.
#[cfg(target_os = "linux")]
fn die_with_parent(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec only async-signal-safe calls: prctl, getppid, _exit
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_: &mut Command) {}

/// How to start one worker.
#[derive(Debug, Clone)]
pub struct WorkerCommand {
    pub program: PathBuf,
    pub args: Vec<String>,
    /// The first line every started worker reads on its stdin, before any episode id (the
    /// evaluation's resolved job, as JSON on one line); a restarted worker gets it again.
    pub job: Option<String>,
    /// `RAYON_NUM_THREADS` for each worker (the threads candle's kernels use); `None` leaves
    /// the environment as it is. See [`threads_per_worker`].
    pub threads: Option<usize>,
}

/// The threads each of `workers` workers gets: the machine's cores shared out, at least 1, or
/// `None` where the user set `RAYON_NUM_THREADS` (their setting then reaches every worker).
/// candle's second thread pays little at these sizes while the workers' renderers and
/// thread pools contend for the cores: on the 2-core VM, 2 workers of 1 thread each evaluated
/// 16 val_unseen episodes in 25.0 s against 41.2 s with 2 threads each, the same records
/// (docs/PERFORMANCE.md).
pub fn threads_per_worker(workers: usize) -> Option<usize> {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Some((cores / workers.max(1)).max(1))
}

/// What a worker slot reports for an episode.
#[derive(Debug)]
pub enum Outcome {
    Record(Box<EpisodeRecord>),
    /// The episode failed twice with a dead or hung worker.
    Failed {
        episode_id: String,
        error: String,
    },
}

struct Worker {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
}

impl Worker {
    fn spawn(cmd: &WorkerCommand, startup: Duration, slot: usize) -> Result<Worker> {
        let mut command = Command::new(&cmd.program);
        if let Some(n) = cmd.threads {
            command.env("RAYON_NUM_THREADS", n.to_string());
        }
        command
            .args(&cmd.args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        die_with_parent(&mut command);
        let mut child = command.spawn().map_err(io(format!(
            "worker slot {slot}: starting {}",
            cmd.program.display()
        )))?;
        let missing = |what: &str| {
            io(format!("worker slot {slot}: its {what}"))(std::io::Error::other("not piped"))
        };
        let stdin = child.stdin.take().ok_or_else(|| missing("stdin"))?;
        let stdout = child.stdout.take().ok_or_else(|| missing("stdout"))?;
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut w = Worker {
            child,
            stdin,
            lines,
        };
        if let Some(job) = &cmd.job {
            debug_assert!(!job.contains('\n'), "the job is one line");
            writeln!(w.stdin, "{job}")
                .and_then(|_| w.stdin.flush())
                .map_err(io(format!("worker slot {slot}: sending the job")))?;
        }
        match w.lines.recv_timeout(startup) {
            Ok(l) if l == "ready" => Ok(w),
            Ok(line) => {
                w.kill();
                Err(WorkerError::NotReady { slot, line })
            }
            Err(_) => {
                w.kill();
                Err(WorkerError::Startup {
                    slot,
                    seconds: startup.as_secs(),
                })
            }
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Runs one episode; `Err` when the worker died or hung.
    fn run(&mut self, id: &str, timeout: Duration) -> std::result::Result<EpisodeRecord, String> {
        writeln!(self.stdin, "{id}")
            .and_then(|_| self.stdin.flush())
            .map_err(|e| format!("worker stdin: {e}"))?;
        match self.lines.recv_timeout(timeout) {
            Ok(line) => serde_json::from_str(&line)
                .map_err(|e| format!("worker sent a malformed record: {e}")),
            Err(RecvTimeoutError::Timeout) => {
                Err(format!("worker hung for more than {} s", timeout.as_secs()))
            }
            Err(RecvTimeoutError::Disconnected) => {
                let status = self
                    .child
                    .wait()
                    .map(|s| s.to_string())
                    .unwrap_or_else(|e| e.to_string());
                Err(format!("worker crashed ({status})"))
            }
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Runs `episodes` on `n` workers; every outcome goes to `sink` as it arrives (in completion
/// order). Stops dispatching when `stop` is set. The first error, the sink's or a worker that
/// cannot start, ends the run.
pub fn run_parallel<E: From<WorkerError>>(
    cmd: &WorkerCommand,
    episodes: Vec<String>,
    n: usize,
    timeout: Duration,
    stop: Arc<AtomicBool>,
    mut sink: impl FnMut(Outcome) -> Result<(), E>,
) -> Result<(), E> {
    let queue: Arc<Mutex<VecDeque<(String, u32)>>> =
        Arc::new(Mutex::new(episodes.into_iter().map(|e| (e, 0)).collect()));
    let (tx, rx): (Sender<Result<Outcome>>, Receiver<Result<Outcome>>) = channel();
    let startup = Duration::from_secs(600);
    let mut handles = vec![];
    for slot in 0..n.max(1) {
        let (queue, tx, stop, cmd) = (queue.clone(), tx.clone(), stop.clone(), cmd.clone());
        handles.push(std::thread::spawn(move || {
            let mut worker: Option<Worker> = None;
            loop {
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let Some((id, attempt)) = queue.lock().ok().and_then(|mut q| q.pop_front()) else {
                    break;
                };
                if worker.is_none() {
                    match Worker::spawn(&cmd, startup, slot) {
                        Ok(w) => worker = Some(w),
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            break;
                        }
                    }
                }
                let Some(w) = worker.as_mut() else { break };
                match w.run(&id, timeout) {
                    Ok(rec) => {
                        let _ = tx.send(Ok(Outcome::Record(Box::new(rec))));
                    }
                    Err(error) => {
                        tracing::warn!(episode = %id, slot, %error, "restarting the worker");
                        worker = None; // dropped: killed
                        if attempt == 0 {
                            if let Ok(mut q) = queue.lock() {
                                q.push_front((id, 1));
                            }
                        } else {
                            let _ = tx.send(Ok(Outcome::Failed {
                                episode_id: id,
                                error: format!("{error}; failed again after a restart"),
                            }));
                        }
                    }
                }
            }
        }));
    }
    drop(tx);
    let mut first_err = None;
    for o in rx {
        match o {
            Ok(o) => sink(o)?,
            Err(e) => {
                stop.store(true, Ordering::SeqCst);
                first_err.get_or_insert(e);
            }
        }
    }
    for h in handles {
        let _ = h.join();
    }
    match first_err {
        Some(e) => Err(e.into()),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::threads_per_worker;

    #[test]
    fn the_workers_share_the_cores_unless_the_user_set_the_threads() {
        if std::env::var_os("RAYON_NUM_THREADS").is_some() {
            assert_eq!(threads_per_worker(2), None);
            return;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(threads_per_worker(1), Some(cores));
        assert_eq!(threads_per_worker(cores), Some(1));
        assert_eq!(threads_per_worker(10 * cores), Some(1), "at least one");
        assert_eq!(threads_per_worker(0), Some(cores));
    }
}
