//! [`RtConfig`] (what a process asks for) and [`apply`] (what it got, as an [`RtReport`]).

use core::fmt;

use serde::{Deserialize, Serialize};

use crate::setup::{
    lock_memory, pin_to_core, prefault_stack, set_fifo, set_timer_slack_ns, DmaLatencyGuard,
    RtError,
};

/// Real-time settings of one process, e.g. the `[rt]` table of a process's TOML config.
///
/// Every field defaults to "leave the OS default alone", so `RtConfig::default()` changes
/// nothing. Unknown keys are an error (`deny_unknown_fields`), so a typo does not silently
/// turn a setting off.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// `SCHED_FIFO` priority (1..=99) for the calling thread; `None` keeps `SCHED_OTHER`.
    pub priority: Option<i32>,
    /// Core to pin the calling thread to; `None` leaves the affinity alone.
    pub core: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub mlock: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 for the lifetime of the returned [`RtReport`].
    pub dma_latency: bool,
    /// Bytes of stack to prefault (0 = skip). 512 KiB is plenty for the loops here.
    pub prefault_stack_bytes: usize,
    /// Timer slack for the calling thread in ns (`None` keeps the 50 us default;
    /// 1 is the minimum). Matters only for `SCHED_OTHER` threads.
    pub timer_slack_ns: Option<u64>,
}

impl RtConfig {
    /// The full real-time profile: FIFO at `priority`, pinned to `core`, memory locked,
    /// DMA latency held at 0, 512 KiB of stack prefaulted, 1 ns timer slack.
    pub fn realtime(priority: i32, core: usize) -> Self {
        Self {
            priority: Some(priority),
            core: Some(core),
            mlock: true,
            dma_latency: true,
            prefault_stack_bytes: 512 * 1024,
            timer_slack_ns: Some(1),
        }
    }
}

/// Which setup step an [`RtStep`] reports on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtStepKind {
    /// [`pin_to_core`].
    PinToCore(usize),
    /// [`set_timer_slack_ns`].
    TimerSlack(u64),
    /// [`lock_memory`].
    LockMemory,
    /// [`prefault_stack`].
    PrefaultStack(usize),
    /// [`DmaLatencyGuard::zero`].
    DmaLatency,
    /// [`set_fifo`].
    Fifo(i32),
}

impl fmt::Display for RtStepKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RtStepKind::PinToCore(c) => write!(f, "pin to core {c}"),
            RtStepKind::TimerSlack(ns) => write!(f, "timer slack {ns} ns"),
            RtStepKind::LockMemory => write!(f, "mlockall"),
            RtStepKind::PrefaultStack(b) => write!(f, "prefault {b} bytes of stack"),
            RtStepKind::DmaLatency => write!(f, "hold /dev/cpu_dma_latency at 0"),
            RtStepKind::Fifo(p) => write!(f, "SCHED_FIFO priority {p}"),
        }
    }
}

/// The outcome of one setup step.
#[derive(Debug)]
pub struct RtStep {
    /// The step.
    pub kind: RtStepKind,
    /// `Ok` when applied; the refusal (with the OS error) otherwise.
    pub outcome: Result<(), RtError>,
}

/// What [`apply`] did. **Keep it alive** for as long as the real-time settings should hold: it
/// owns the [`DmaLatencyGuard`], whose drop withdraws the DMA latency request.
#[derive(Debug, Default)]
pub struct RtReport {
    /// Every step that was requested, in the order it was attempted.
    pub steps: Vec<RtStep>,
    /// The held DMA latency request, if it was requested and granted.
    pub dma_guard: Option<DmaLatencyGuard>,
}

impl RtReport {
    /// True when every requested step succeeded (also true when nothing was requested).
    pub fn all_applied(&self) -> bool {
        self.steps.iter().all(|s| s.outcome.is_ok())
    }

    /// The steps the OS refused.
    pub fn refused(&self) -> impl Iterator<Item = (&RtStepKind, &RtError)> {
        self.steps
            .iter()
            .filter_map(|s| s.outcome.as_ref().err().map(|e| (&s.kind, e)))
    }

    /// The steps that succeeded.
    pub fn applied(&self) -> impl Iterator<Item = &RtStepKind> {
        self.steps
            .iter()
            .filter(|s| s.outcome.is_ok())
            .map(|s| &s.kind)
    }

    /// Logs the report with `tracing`: one `info!` per applied step, one `warn!` per refusal.
    /// `who` names the process (e.g. `"plant"`).
    pub fn log(&self, who: &str) {
        for step in &self.steps {
            match &step.outcome {
                Ok(()) => tracing::info!(process = who, "rt: {} applied", step.kind),
                Err(e) => tracing::warn!(
                    process = who,
                    "rt: {} REFUSED ({e}); continuing without it",
                    step.kind
                ),
            }
        }
    }
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.steps.is_empty() {
            return write!(f, "no real-time settings requested");
        }
        for (i, step) in self.steps.iter().enumerate() {
            if i > 0 {
                write!(f, "; ")?;
            }
            match &step.outcome {
                Ok(()) => write!(f, "{}: ok", step.kind)?,
                Err(e) => write!(f, "{}: refused ({e})", step.kind)?,
            }
        }
        Ok(())
    }
}

/// Applies `cfg` to the calling thread/process and reports each step; never fails as a whole.
///
/// Order: pin to core, timer slack, mlockall, prefault stack, DMA latency, and `SCHED_FIFO`
/// last, so that the setup's own page faults happen before the thread becomes real-time.
/// Call it from the thread that runs the loop, before creating the iceoryx2 node.
pub fn apply(cfg: &RtConfig) -> RtReport {
    let mut report = RtReport::default();
    let mut step = |kind: RtStepKind, outcome: Result<(), RtError>| {
        report.steps.push(RtStep { kind, outcome });
    };
    if let Some(core) = cfg.core {
        step(RtStepKind::PinToCore(core), pin_to_core(core));
    }
    if let Some(ns) = cfg.timer_slack_ns {
        step(RtStepKind::TimerSlack(ns), set_timer_slack_ns(ns));
    }
    if cfg.mlock {
        step(RtStepKind::LockMemory, lock_memory());
    }
    if cfg.prefault_stack_bytes > 0 {
        step(
            RtStepKind::PrefaultStack(cfg.prefault_stack_bytes),
            prefault_stack(cfg.prefault_stack_bytes),
        );
    }
    let mut dma_guard = None;
    if cfg.dma_latency {
        match DmaLatencyGuard::zero() {
            Ok(g) => {
                dma_guard = Some(g);
                step(RtStepKind::DmaLatency, Ok(()));
            }
            Err(e) => step(RtStepKind::DmaLatency, Err(e)),
        }
    }
    if let Some(p) = cfg.priority {
        step(RtStepKind::Fifo(p), set_fifo(p));
    }
    report.dma_guard = dma_guard;
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_requests_nothing() {
        let report = apply(&RtConfig::default());
        assert!(report.steps.is_empty());
        assert!(report.all_applied());
        assert!(report.dma_guard.is_none());
        assert_eq!(report.to_string(), "no real-time settings requested");
    }

    #[test]
    fn toml_round_trip_and_defaults() {
        let cfg: RtConfig = toml::from_str("priority = 80\ncore = 1\nmlock = true\n").unwrap();
        assert_eq!(cfg.priority, Some(80));
        assert_eq!(cfg.core, Some(1));
        assert!(cfg.mlock);
        assert!(!cfg.dma_latency);
        assert_eq!(cfg.prefault_stack_bytes, 0);
        let back: RtConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let empty: RtConfig = toml::from_str("").unwrap();
        assert_eq!(empty, RtConfig::default());
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = toml::from_str::<RtConfig>("priorty = 80\n").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
    }

    #[test]
    fn refusals_are_reported_not_fatal() {
        std::thread::spawn(|| {
            let cfg = RtConfig {
                priority: Some(0),     // invalid: refused before any syscall
                core: Some(1_000_000), // no such core
                timer_slack_ns: Some(1),
                ..RtConfig::default()
            };
            let report = apply(&cfg);
            assert_eq!(report.steps.len(), 3);
            assert!(!report.all_applied());
            let refused: Vec<_> = report.refused().map(|(k, _)| *k).collect();
            assert_eq!(
                refused,
                vec![RtStepKind::PinToCore(1_000_000), RtStepKind::Fifo(0)]
            );
            assert_eq!(
                report.applied().copied().collect::<Vec<_>>(),
                vec![RtStepKind::TimerSlack(1)]
            );
            let text = report.to_string();
            assert!(text.contains("refused"), "{text}");
            report.log("test");
        })
        .join()
        .unwrap();
    }
}
