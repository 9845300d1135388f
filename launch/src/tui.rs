//! `launch run --tui` and `launch soak --tui`: the live view (`launch top`) in the
//! foreground while the launcher supervises the run.
//!
//! The view is a child process (`launch top <run>`), so that drawing never delays the
//! launcher's supervision. While it runs, the launcher's and the run's processes' own output
//! (their logs, the soak's interval lines) goes to `<out>/launch.log` instead of the
//! terminal; the terminal is the view's. When the view ends (`q`, or the run ended), the
//! terminal is the launcher's again and the run's last lines are printed as usual. Ctrl-C in
//! the view stops the run (the view sends the launcher SIGINT), as it would without `--tui`.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use nmpc_msgs::RunId;
use tracing::warn;

/// The log the run's output goes to while the view is up.
pub const LOG_FILE: &str = "launch.log";

/// The foreground view of one run.
pub struct Tui {
    saved_out: OwnedFd,
    saved_err: OwnedFd,
    log: PathBuf,
    child: Option<Child>,
    started: bool,
}

fn dup(fd: i32) -> Result<OwnedFd> {
    // SAFETY: dup returns a new descriptor we own, or -1.
    let d = unsafe { libc::dup(fd) };
    if d < 0 {
        bail!("dup({fd}): {}", std::io::Error::last_os_error());
    }
    // SAFETY: `d` is a fresh descriptor owned by nobody else.
    Ok(unsafe { OwnedFd::from_raw_fd(d) })
}

fn dup2(from: i32, to: i32) -> Result<()> {
    // SAFETY: plain descriptor duplication.
    if unsafe { libc::dup2(from, to) } < 0 {
        bail!("dup2({from}, {to}): {}", std::io::Error::last_os_error());
    }
    Ok(())
}

impl Tui {
    /// Refuses unless stdout is a terminal; then sends this process's stdout and stderr to
    /// `<dir>/launch.log` (the children inherit it).
    pub fn prepare(dir: &Path) -> Result<Self> {
        // SAFETY: isatty has no preconditions.
        if unsafe { libc::isatty(1) } != 1 {
            bail!("--tui needs a terminal on stdout (use `launch top --once` from a script)");
        }
        let log = dir.join(LOG_FILE);
        let file =
            nmpc_fs::create_file(&log).with_context(|| format!("creating {}", log.display()))?;
        let saved_out = dup(1)?;
        let saved_err = dup(2)?;
        dup2(file.as_raw_fd(), 1)?;
        dup2(file.as_raw_fd(), 2)?;
        Ok(Self {
            saved_out,
            saved_err,
            log,
            child: None,
            started: false,
        })
    }

    /// Starts the view of `run` (once; from the supervision hook, after the run's card is
    /// written).
    pub fn start_once(&mut self, run: &RunId) {
        if self.started {
            return;
        }
        self.started = true;
        let spawned = (|| -> Result<Child> {
            let exe = std::env::current_exe().context("the launcher's own path")?;
            Ok(Command::new(exe)
                .args(["top", run.as_str(), "--ctrl-c-stops"])
                .arg(std::process::id().to_string())
                .stdin(Stdio::inherit())
                .stdout(Stdio::from(self.saved_out.try_clone()?))
                .stderr(Stdio::from(self.saved_err.try_clone()?))
                .spawn()?)
        })();
        match spawned {
            Ok(c) => self.child = Some(c),
            Err(e) => warn!("cannot start the live view: {e:#}"),
        }
    }

    /// Waits for the view to end (it ends a second after the run's monitor), then gives the
    /// terminal back.
    pub fn finish(mut self) {
        if let Some(mut c) = self.child.take() {
            let until = Instant::now() + Duration::from_secs(5);
            loop {
                match c.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() >= until => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        }
        let _ = dup2(self.saved_out.as_raw_fd(), 1);
        let _ = dup2(self.saved_err.as_raw_fd(), 2);
        nmpc_node::outln!("the run's log: {}", self.log.display());
    }
}
