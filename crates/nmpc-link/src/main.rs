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
//! Ends on SIGINT/SIGTERM. Exit codes: 0 ended by a signal, 1 a tunnel failure, 2 bad
//! arguments.

use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use iceoryx2_link::Link;
use iceoryx2_link_backend::AllowList;
use iceoryx2_link_tunnel::Tunnel;
use nmpc_link::UdpCarrier;
use nmpc_msgs::iceoryx2::prelude::ServiceName;
use nmpc_msgs::{RunId, WaitCtx};
use tracing::{info, warn};

/// Polls between two discoveries (500 ms at the default 10 ms poll).
const DISCOVER_EVERY: u64 = 50;

/// iceoryx2's link tunnel over UDP between two fixed hosts.
#[derive(Parser, Debug)]
#[command(name = "nmpc-link-udp", version, about)]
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
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("nmpc-link-udp: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> Result<()> {
    let run = RunId::new(&args.run).with_context(|| format!("--run {:?}", args.run))?;
    let config = nmpc_msgs::run_config(&run).context("the run's iceoryx2 config")?;
    let node = nmpc_msgs::create_watcher_node(&run, "link").context("the tunnel's node")?;
    let carrier = UdpCarrier::create(args.bind, args.peer)
        .with_context(|| format!("binding {} (UDP)", args.bind))?;
    let allow = if args.allow.is_empty() {
        vec![nmpc_msgs::status::status_service(&run)]
    } else {
        args.allow.clone()
    };
    let allow_list = AllowList::new(&allow);
    let mut tunnel = Link::new(node, Tunnel::new(carrier, &config))
        .with_filter(move |name: &ServiceName| allow_list.admits(name.as_str()));
    // Installs iceoryx2's SIGINT/SIGTERM handler.
    let _signals = WaitCtx::new().context("the signal handler")?;
    info!(
        "nmpc-link-udp: run {run}, {} <-> {}, allowing {allow:?}",
        args.bind, args.peer
    );
    let poll = Duration::from_millis(args.poll_ms);
    // Discovery lists the services in shared memory and the peer's offers: every
    // DISCOVER_EVERY polls (new services are rare: a run's status is there from its start);
    // the relay moves the samples every poll.
    let mut round = 0u64;
    loop {
        if round.is_multiple_of(DISCOVER_EVERY) {
            if let Err(e) = tunnel.discover() {
                warn!("discovery failed: {e:?}");
            }
        }
        round += 1;
        if let Err(e) = tunnel.propagate() {
            warn!("propagation failed: {e:?}");
        }
        let next = nmpc_rt::now_ns() + poll.as_nanos() as u64;
        if nmpc_msgs::sleep_until_or_terminated(next) {
            info!("nmpc-link-udp: terminated");
            return Ok(());
        }
    }
}
