//! `nmpc-link-udp`: iceoryx2's link tunnel (0.10) between two hosts over [`UdpCarrier`]: run
//! one on each host, each bound to its own address and pointed at the other's.
//!
//! ```text
//! nmpc-link-udp --run ID --bind 10.77.0.1:7447 --peer 10.77.0.2:7447 [--allow SERVICE]... [--poll-ms 10]
//! ```
//!
//! The tunnel mirrors the services it is allowed (default: the run's live status,
//! `<run>/status`) on the other host; `launch top ID` there shows the run. The loop's own
//! services cannot cross (one publisher each: the tunnel's mirror needs a publisher slot).
//! Frames of services the tunnel does not bridge are dropped and counted (memory stays
//! bounded whatever the peer sends, see [`nmpc_link::Inboxes`]); the counts are logged at most
//! every [`DROP_LOG_EVERY`] while they grow, and at the end.
//!
//! Ends on SIGINT/SIGTERM: its node goes, and when nothing else uses the run any more (no
//! launcher holds its lock, no node of it is alive: the watching host's side, or a run that
//! ended) the run's files of this user go too, so that the tunnel leaves nothing behind.
//!
//! | exit | when |
//! |---|---|
//! | 0 | ended by SIGINT or SIGTERM, its iceoryx2 files removed |
//! | 1 | not used: a failed discovery or relay round is logged and the next round tries again |
//! | 2 | bad arguments, refused before anything started: a `--run` that is not a run id, an address that does not parse, a `--poll-ms` out of 1..=1000 |
//! | 3 | the tunnel could not be set up (the run's iceoryx2 config, its node, binding `--bind`, the signal handler) or its files not removed at the end |

use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use iceoryx2_link::Link;
use iceoryx2_link_backend::AllowList;
use iceoryx2_link_tunnel::Tunnel;
use nmpc_link::{Counters, Dropped, UdpCarrier};
use nmpc_msgs::iceoryx2::prelude::ServiceName;
use nmpc_msgs::RunId;
use nmpc_node::{EXIT_IO, EXIT_OK, EXIT_USAGE};
use tracing::{error, info, warn};

/// Polls between two discoveries (500 ms at the default 10 ms poll).
const DISCOVER_EVERY: u64 = 50;

/// The drop counts are logged at most this often while they grow: a peer that floods the
/// tunnel must not flood its log too.
const DROP_LOG_EVERY: Duration = Duration::from_secs(10);

/// iceoryx2's link tunnel over UDP between two fixed hosts.
#[derive(Parser, Debug)]
#[command(
    name = "nmpc-link-udp",
    version,
    about,
    after_long_help = "Exit codes: 0 ended by SIGINT/SIGTERM (its iceoryx2 files removed); \
2 bad arguments (a --run that is not a run id, an address that does not parse); \
3 the tunnel could not be set up (the run's iceoryx2 config or node, binding --bind) or its \
files could not be removed at the end. 1 is not used: a failed round is logged and retried."
)]
struct Args {
    /// The run whose services cross (its iceoryx2 prefix).
    #[arg(long)]
    run: String,
    /// This host's address and port (UDP).
    #[arg(long)]
    bind: SocketAddr,
    /// The other host's tunnel.
    #[arg(long)]
    peer: SocketAddr,
    /// A service name pattern allowed through (`*` and `?` wildcards); default `<run>/status`.
    #[arg(long)]
    allow: Vec<String>,
    /// How often the tunnel looks for local changes and relays, ms.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1000))]
    poll_ms: u64,
}

fn main() -> ExitCode {
    nmpc_node::init_logging();
    let args = Args::parse();
    let run = match RunId::new(&args.run) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: --run {:?}: {e}", args.run);
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let dropped = match serve(&args, &run) {
        Ok(d) => d,
        Err(e) => {
            error!("nmpc-link-udp: {e:#}");
            return ExitCode::from(EXIT_IO);
        }
    };
    info!("nmpc-link-udp: terminated; dropped {dropped}");
    // The tunnel (and with it its node) is gone: the run's files go too when nothing else
    // uses the run.
    match nmpc_msgs::remove_if_unused(&run) {
        Ok(Some(r)) => {
            info!(
                "nmpc-link-udp: nothing else uses run {run}: removed its {} file(s)",
                r.removed.len()
            );
            ExitCode::from(EXIT_OK)
        }
        Ok(None) => ExitCode::from(EXIT_OK),
        Err(e) => {
            error!("nmpc-link-udp: removing run {run}'s files: {e}");
            ExitCode::from(EXIT_IO)
        }
    }
}

/// Sets the tunnel up and relays until SIGINT/SIGTERM; what its carrier dropped.
fn serve(args: &Args, run: &RunId) -> Result<Dropped> {
    // Before anything is created: a signal from now on ends the loop below, not the process.
    nmpc_msgs::capture_termination_signals();
    let config = nmpc_msgs::run_config(run).context("the run's iceoryx2 config")?;
    let node = nmpc_msgs::create_watcher_node(run, "link").context("the tunnel's node")?;
    let carrier = UdpCarrier::create(args.bind, args.peer)
        .with_context(|| format!("binding {} (UDP)", args.bind))?;
    let counters = carrier.counters();
    let allow = if args.allow.is_empty() {
        vec![nmpc_msgs::status::status_service(run)]
    } else {
        args.allow.clone()
    };
    let allow_list = AllowList::new(&allow);
    let mut tunnel = Link::new(node, Tunnel::new(carrier, &config))
        .with_filter(move |name: &ServiceName| allow_list.admits(name.as_str()));
    info!(
        "nmpc-link-udp: run {run}, {} <-> {}, allowing {allow:?}",
        args.bind, args.peer
    );
    let poll = Duration::from_millis(args.poll_ms);
    let mut drops = DropLog::new(counters);
    // Discovery lists the services in shared memory and the peer's offers: every
    // DISCOVER_EVERY polls (new services are rare: a run's status is there from its start);
    // the relay moves the samples every poll.
    let mut round = 0u64;
    loop {
        if round.is_multiple_of(DISCOVER_EVERY) {
            if let Err(e) = tunnel.discover() {
                warn!("discovery failed: {e:?}");
            }
            drops.maybe_log();
        }
        round += 1;
        if let Err(e) = tunnel.propagate() {
            warn!("propagation failed: {e:?}");
        }
        let next = nmpc_rt::now_ns() + poll.as_nanos() as u64;
        // A signal caught while this round ran did not interrupt a sleep: ask first.
        if nmpc_msgs::termination_requested() || nmpc_msgs::sleep_until_or_terminated(next) {
            return Ok(drops.counters.dropped());
        }
    }
}

/// Logs what the carrier dropped, at most every [`DROP_LOG_EVERY`] and only when it grew.
struct DropLog {
    counters: Counters,
    logged: u64,
    at: Option<Instant>,
}

impl DropLog {
    fn new(counters: Counters) -> Self {
        Self {
            counters,
            logged: 0,
            at: None,
        }
    }

    fn maybe_log(&mut self) {
        let d = self.counters.dropped();
        let due = self.at.is_none_or(|t| t.elapsed() >= DROP_LOG_EVERY);
        if d.total() > self.logged && due {
            let (services, bytes) = self.counters.inboxes();
            warn!("nmpc-link-udp: dropped so far {d}; {services} service(s) bridged, {bytes} bytes waiting");
            self.logged = d.total();
            self.at = Some(Instant::now());
        }
    }
}
