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
they are this user's (a file of another user with the prefix is not the run's: it is reported as \
skipped and left alone, and has no say in whether the run's own files go); no launcher holds the run's lock (/dev/shm/nmpc_<run id>.launcher.lock); \
none of its iceoryx2 nodes is alive (a probe or an `iox2` subscriber still attached keeps it); \
for a run without a lock, the pid its default id names is not running and its newest file is \
over 3 s old. Other runs are listed as kept, with the reason.

Output: one line per run found (removed, would remove, or kept, and why), one `skipped` line per \
file of another user that carries a run's prefix, then a summary line.

Exit codes: 0 done (also when there was nothing to remove, or only live runs were found); \
1 a dead run's files could not all be removed (the line says which and why); \
2 bad arguments, or iceoryx2's directory is not safe to use (another user's link or \
directory, or writable by others: the message names it); 3 it could not be read.")]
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
    /// Files of other users with a run's prefix, left alone.
    skipped: usize,
}

fn summarise(cleaned: &[Cleaned]) -> Summary {
    let mut s = Summary::default();
    for c in cleaned {
        s.skipped += c.found.foreign.len();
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
            // Nothing of this user's: not a run of ours to keep (its files are skipped).
            None if c.found.files.is_empty() => {}
            None => s.kept_runs += 1,
        }
    }
    s
}

/// Runs the command: see [`CleanArgs`] for the exit codes.
pub fn run(args: &CleanArgs) -> ExitCode {
    if let Err(e) = nmpc_msgs::check_root_dir() {
        eprintln!("error: {e}");
        // As for a run: a directory that is not safe to use is refused (the user fixes it);
        // one that cannot be read is the machine's failure.
        let code = match e {
            nmpc_msgs::IpcError::Io { .. } => nmpc_node::EXIT_IO,
            _ => nmpc_node::EXIT_USAGE,
        };
        return ExitCode::from(code);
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
            None if c.found.files.is_empty() => {}
            None => nmpc_node::outln!("kept          {run}: {n} files ({})", c.found.verdict),
        }
        for (path, uid) in &c.found.foreign {
            nmpc_node::outln!(
                "skipped       {run}: {} not ours (uid {uid}), left alone",
                path.display()
            );
        }
    }
    let s = summarise(&cleaned);
    let verb = if args.dry_run {
        "would remove"
    } else {
        "removed"
    };
    nmpc_node::outln!(
        "clean: {verb} {} files of {} dead run(s); kept {} run(s); {} failed; skipped {} file(s) of other users",
        s.files,
        s.dead_runs,
        s.kept_runs,
        s.failed_runs,
        s.skipped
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
