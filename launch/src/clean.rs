//! `launch clean`: removes what dead runs left in `/dev/shm` and under `/tmp/iceoryx2`; and
//! the same, quietly, at the start of every run, soak and bench.

use std::process::ExitCode;

use nmpc_msgs::{remove_dead_runs, Cleaned};
use tracing::{info, warn};

use nmpc_node::EXIT_FAILED;

/// `launch clean` arguments.
#[derive(clap::Args, Debug, Clone)]
#[command(after_long_help = "\
A run's files (every name starts with nmpc_<run id>.) are removed only when all of these hold: \
they are this user's; no launcher holds the run's lock (/dev/shm/nmpc_<run id>.launcher.lock); \
none of its iceoryx2 nodes is alive (a probe or an `iox2` subscriber still attached keeps it); \
for a run without a lock, the pid its default id names is not running and its newest file is \
over 3 s old. Other runs are listed as kept, with the reason.

Output: one line per run found (removed, would remove, or kept, and why), then a summary line.

Exit codes: 0 done (also when there was nothing to remove, or only live runs were found); \
1 a dead run's files could not all be removed (the line says which and why); \
2 bad arguments.")]
pub struct CleanArgs {
    /// List what would be removed (every file) and what is kept (and why); remove nothing.
    #[arg(long)]
    pub dry_run: bool,
}

/// What one pass did, in counts.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct Summary {
    dead_runs: usize,
    files: usize,
    kept_runs: usize,
    failed_runs: usize,
}

fn summarise(cleaned: &[Cleaned]) -> Summary {
    let mut s = Summary::default();
    for c in cleaned {
        match &c.removal {
            Some(Ok(_)) => {
                s.dead_runs += 1;
                s.files += c.found.files.len();
            }
            Some(Err(_)) => s.failed_runs += 1,
            None if c.found.verdict.is_dead() => {
                s.dead_runs += 1;
                s.files += c.found.files.len();
            }
            None => s.kept_runs += 1,
        }
    }
    s
}

/// Runs the command: see [`CleanArgs`] for the exit codes.
pub fn run(args: &CleanArgs) -> ExitCode {
    if let Err(e) = nmpc_msgs::check_root_dir() {
        eprintln!("error: {e}");
        return ExitCode::from(EXIT_FAILED);
    }
    let cleaned = match remove_dead_runs(args.dry_run, None) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: finding the runs' files: {e}");
            return ExitCode::from(EXIT_FAILED);
        }
    };
    for c in &cleaned {
        let (run, n) = (&c.found.run, c.found.files.len());
        match &c.removal {
            Some(Ok(r)) => nmpc_node::outln!(
                "removed       {run}: {n} files ({} dead node(s) cleaned by iceoryx2, then {} files and {} directories swept)",
                r.dead_nodes_cleaned,
                r.removed.len(),
                r.removed_dirs.len()
            ),
            Some(Err(e)) => nmpc_node::outln!("failed        {run}: {n} files: {e}"),
            None if c.found.verdict.is_dead() => {
                nmpc_node::outln!("would remove  {run}: {n} files (dead)");
                for f in &c.found.files {
                    nmpc_node::outln!("                {}", f.display());
                }
            }
            None => nmpc_node::outln!("kept          {run}: {n} files ({})", c.found.verdict),
        }
    }
    let s = summarise(&cleaned);
    let verb = if args.dry_run {
        "would remove"
    } else {
        "removed"
    };
    nmpc_node::outln!(
        "clean: {verb} {} files of {} dead run(s); kept {} run(s); {} failed",
        s.files,
        s.dead_runs,
        s.kept_runs,
        s.failed_runs
    );
    if s.failed_runs > 0 {
        ExitCode::from(EXIT_FAILED)
    } else {
        ExitCode::SUCCESS
    }
}

/// At the start of a run, before it takes its lock: removes what dead runs left (also a dead
/// run of the same id), logging what it did. Never fails the run: a run that cannot be
/// cleaned is logged and left for `launch clean`.
pub fn at_start() {
    let cleaned = match remove_dead_runs(false, None) {
        Ok(c) => c,
        Err(e) => {
            warn!("finding what dead runs left: {e}");
            return;
        }
    };
    for c in &cleaned {
        if let Some(Err(e)) = &c.removal {
            warn!(run = %c.found.run, "removing what a dead run left: {e}");
        }
    }
    let s = summarise(&cleaned);
    if s.dead_runs > 0 {
        info!(
            files = s.files,
            runs = s.dead_runs,
            "removed what dead runs left in shared memory"
        );
    }
}
