//! Each recorded topic's fields, with their units, in one list per topic ([`Fields`] writes
//! them as a message or as the schema). Joint vectors are read through
//! [`JointVec::as_slice`], so any joint count is exported as it is.
//!
//! Besides the message's own fields, a few a plot wants are derived where the message holds
//! what they need: the latencies of `docs/processes.md` in us (`monitor/src/timing.rs` keeps
//! the same differences in its histograms); on `/truth`, the reference `qr(t_k)` and the
//! tracking error `e = q - qr` (the paper's eq. (4) error, the one the bounds judge), and the
//! observer's angle error `qhat - q` when the record holds estimate `k` (it is published
//! before truth `k`, so it is at hand in a small ring).

use nmpc_core::Scenario;
use nmpc_msgs::{
    Command, CommandStatus, Control, Estimate, EstimateStatus, Header, HoldReason, JointVec,
    Measurement, PlantState, TickKind, Truth, NO_SEQ,
};

use super::fields::Fields;

/// The name of a code this build does not know.
struct Unknown;

impl std::fmt::Debug for Unknown {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Unknown")
    }
}

/// A seq as JSON: `NO_SEQ` (none yet) is -1, so that a viewer's doubles hold every value.
fn seq(v: u64) -> Option<i64> {
    Some(if v == NO_SEQ { -1 } else { v as i64 })
}

fn ns(v: u64) -> Option<i64> {
    Some(v.min(i64::MAX as u64) as i64)
}

/// `to - from` in us, `None` when either clock reading is missing (0).
fn us_between(from: u64, to: u64) -> Option<f64> {
    (from != 0 && to != 0).then(|| (to as f64 - from as f64) / 1e3)
}

fn header(h: &Header, s: &mut dyn Fields) {
    s.int("seq", "tick k (Control: the message count)", seq(h.seq));
    s.num(
        "sample_time_s",
        "sample time t_k = k h since tick 0 [s]",
        Some(h.sample_time_ns as f64 / 1e9),
    );
    s.int(
        "publish_time_ns",
        "CLOCK_MONOTONIC when it was published [ns]",
        ns(h.publish_time_ns),
    );
    match TickKind::from_u32(h.kind) {
        Some(k) => s.name("tick_kind", "Tick, WarmUp or Skipped", &k),
        None => s.name("tick_kind", "Tick, WarmUp or Skipped", &Unknown),
    }
}

fn vec_of(v: &JointVec) -> Option<&[f64]> {
    Some(v.as_slice())
}

/// `/measurement`.
pub fn measurement(m: &Measurement, s: &mut dyn Fields) {
    header(&m.header, s);
    s.joints(
        "y",
        "rad",
        "measured joint angle y_k = q(t_k) [rad]",
        vec_of(&m.y),
    );
    let u = "torque applied over [t_{k-1}, t_k) [N m]";
    s.joints("applied_u", "nm", u, vec_of(&m.applied_u));
    let eta = "eta^ that came with the applied torque [N m]";
    s.joints("applied_eta", "nm", eta, vec_of(&m.applied_eta));
    s.int(
        "applied_seq",
        "seq of the command applied over [t_{k-1}, t_k) (-1: none yet)",
        seq(m.applied_seq),
    );
    s.int(
        "torque_held",
        "1 when that torque was a hold after a miss",
        Some(i64::from(m.torque_held)),
    );
    plant_state(m.plant_state, s);
}

fn plant_state(v: u32, s: &mut dyn Fields) {
    s.int(
        "plant_state",
        "0 Normal, 1 Holding, 2 Safe",
        Some(i64::from(v)),
    );
    s.name(
        "plant_state_name",
        "the plant's state: Normal, Holding or Safe",
        &PlantState::from_u32(v),
    );
}

/// `/estimate`.
pub fn estimate(e: &Estimate, s: &mut dyn Fields) {
    header(&e.header, s);
    s.joints(
        "qhat",
        "rad",
        "estimated joint angle q^_k [rad]",
        vec_of(&e.qhat),
    );
    let v = "observer velocity state v^_k [rad/s]";
    s.joints("vhat", "rad_s", v, vec_of(&e.vhat));
    s.int(
        "measurement_received_ns",
        "CLOCK_MONOTONIC when the observer received measurement k [ns]",
        ns(e.measurement_received_ns),
    );
    s.int(
        "measurement_published_ns",
        "CLOCK_MONOTONIC when the plant published measurement k [ns]",
        ns(e.measurement_published_ns),
    );
    s.num(
        "hop_measurement_observer_us",
        "measurement k published -> received by the observer [us]",
        us_between(e.measurement_published_ns, e.measurement_received_ns),
    );
    s.num(
        "compute_us",
        "the observer's compute time for tick k [us]",
        Some(e.compute_ns as f64 / 1e3),
    );
    s.int(
        "status",
        "an EstimateStatus code",
        Some(i64::from(e.status)),
    );
    s.name(
        "status_name",
        "how the estimate was made",
        &EstimateStatus::from_u32(e.status),
    );
    s.int(
        "missed",
        "measurements never received just before this one [count]",
        Some(i64::from(e.missed)),
    );
    s.int(
        "applied_seq",
        "seq of the command applied over [t_{k-1}, t_k), from measurement k (-1: none)",
        seq(e.applied_seq),
    );
}

/// `/command`; `estimate_published_ns`: estimate k's publication, when the record holds it.
pub fn command(c: &Command, estimate_published_ns: Option<u64>, s: &mut dyn Fields) {
    header(&c.header, s);
    s.joints("u", "nm", "torque u_k after clipping [N m]", vec_of(&c.u));
    let eta = "disturbance estimate eta^_k [N m]";
    s.joints("eta", "nm", eta, vec_of(&c.eta));
    s.int(
        "clipped_mask",
        "bit i set when joint i's torque was clipped",
        Some(i64::from(c.clipped_mask)),
    );
    s.int("status", "a CommandStatus code", Some(i64::from(c.status)));
    s.name(
        "status_name",
        "whether the command is to be applied",
        &CommandStatus::from_u32(c.status),
    );
    s.int(
        "estimate_received_ns",
        "CLOCK_MONOTONIC when the controller received estimate k [ns]",
        ns(c.estimate_received_ns),
    );
    s.num(
        "hop_estimate_controller_us",
        "estimate k published -> received by the controller [us]",
        estimate_published_ns.and_then(|p| us_between(p, c.estimate_received_ns)),
    );
    s.num(
        "compute_us",
        "the controller's compute time for tick k [us]",
        Some(c.compute_ns as f64 / 1e3),
    );
}

/// What `/truth`'s derived fields need besides the message.
pub struct TruthCtx<'a> {
    /// The recorded scenario (its reference).
    pub scenario: &'a Scenario,
    /// Estimate k's angles, when the record holds it.
    pub qhat: Option<&'a JointVec>,
    /// Command k's publication, when the record holds it.
    pub command_published_ns: Option<u64>,
}

/// `/truth`.
pub fn truth(t: &Truth, ctx: &TruthCtx<'_>, s: &mut dyn Fields) {
    header(&t.header, s);
    let q = t.q.as_slice();
    s.joints("q", "rad", "true joint angle q(t_k) [rad]", Some(q));
    let dq = "true joint velocity q'(t_k) [rad/s]";
    s.joints("qdot", "rad_s", dq, vec_of(&t.qdot));
    let u = "torque applied over [t_k, t_{k+1}) [N m]";
    s.joints("applied_u", "nm", u, vec_of(&t.applied_u));
    let b = "disturbance b(t_k) held over [t_k, t_{k+1}) [N m]";
    s.joints("disturbance", "nm", b, vec_of(&t.disturbance));
    let eta = "eta^ that came with the applied torque [N m]";
    s.joints("applied_eta", "nm", eta, vec_of(&t.applied_eta));
    errors(t, ctx, s);
    s.int(
        "applied_seq",
        "seq of the command applied (-1: none yet)",
        seq(t.applied_seq),
    );
    truth_timing(t, ctx, s);
    s.int(
        "deadline_miss",
        "1 when command k missed its deadline",
        Some(i64::from(t.deadline_miss)),
    );
    s.int(
        "hold_reason",
        "a HoldReason code (0: applied)",
        Some(i64::from(t.hold_reason)),
    );
    s.name(
        "hold_reason_name",
        "why the torque was held",
        &HoldReason::from_u32(t.hold_reason),
    );
    plant_state(t.plant_state, s);
    s.int(
        "invalid_streak",
        "ticks in a row without a valid command [count]",
        Some(i64::from(t.invalid_streak)),
    );
}

/// The reference and the errors of `/truth`.
fn errors(t: &Truth, ctx: &TruthCtx<'_>, s: &mut dyn Fields) {
    let q = t.q.as_slice();
    let r = ctx
        .scenario
        .reference
        .at(t.header.sample_time_ns as f64 / 1e9);
    let qr = r.q.as_slice();
    let n = q.len().min(qr.len());
    let mut e = [0.0; nmpc_msgs::MAX_JOINTS];
    for i in 0..n {
        e[i] = q[i] - qr[i];
    }
    s.joints("qr", "rad", "reference angle qr(t_k) [rad]", Some(&qr[..n]));
    s.joints("e", "rad", "tracking error q - qr [rad]", Some(&e[..n]));
    // The observer's error: the keys of the truth's joint count, absent from a message
    // whose estimate the record lacks.
    let mut eo = [0.0; nmpc_msgs::MAX_JOINTS];
    let observed = match ctx.qhat {
        Some(qhat) => {
            let m = q.len().min(qhat.len());
            for (i, (a, b)) in qhat.as_slice().iter().zip(q).enumerate() {
                eo[i] = a - b;
            }
            Some(&eo[..m])
        }
        None if s.declares() => Some(&eo[..q.len()]),
        None => None,
    };
    let desc = "observer angle error q^ - q (absent when the record lacks estimate k) [rad]";
    s.joints("observer_e", "rad", desc, observed);
}

fn truth_timing(t: &Truth, ctx: &TruthCtx<'_>, s: &mut dyn Fields) {
    s.int(
        "wake_ns",
        "CLOCK_MONOTONIC when the plant woke for tick k [ns]",
        ns(t.wake_ns),
    );
    s.num(
        "wake_lateness_us",
        "wake-up after the deadline t0 + k h (0 in lockstep) [us]",
        Some(t.wake_lateness_ns as f64 / 1e3),
    );
    s.int(
        "measurement_published_ns",
        "CLOCK_MONOTONIC when measurement k was published [ns]",
        ns(t.measurement_published_ns),
    );
    s.int(
        "command_received_ns",
        "CLOCK_MONOTONIC when command k was received (0: it missed) [ns]",
        ns(t.command_received_ns),
    );
    s.num(
        "loop_latency_us",
        "measurement k published -> command k received at the plant (absent on a miss) [us]",
        us_between(t.measurement_published_ns, t.command_received_ns),
    );
    s.num(
        "hop_command_plant_us",
        "command k published -> received by the plant [us]",
        ctx.command_published_ns
            .and_then(|p| us_between(p, t.command_received_ns)),
    );
    s.num(
        "integration_us",
        "the plant's integration (RK4 substeps) time [us]",
        Some(t.integration_ns as f64 / 1e3),
    );
}

/// `/control`.
pub fn control(c: &Control, s: &mut dyn Fields) {
    header(&c.header, s);
    match c.command() {
        Ok(v) => s.name("command", "Start, Stop or Abort", &v),
        Err(_) => s.name("command", "Start, Stop or Abort", &Unknown),
    }
    match c.mode() {
        Ok(m) => s.name("mode", "Realtime or Lockstep", &m),
        Err(_) => s.name("mode", "Realtime or Lockstep", &Unknown),
    }
    s.int(
        "t0_ns",
        "CLOCK_MONOTONIC at which tick 0 is due (Start) [ns]",
        ns(c.t0_ns),
    );
    s.int("period_ns", "the period h [ns]", ns(c.period_ns));
    s.int("n_ticks", "ticks of the run [count]", ns(c.n_ticks));
    s.int(
        "watchdog_ns",
        "how long a lockstep peer may be silent [ns]",
        ns(c.watchdog_ns),
    );
    s.int(
        "warmup_ticks",
        "warm-up rounds before tick 0 [count]",
        ns(c.warmup_ticks),
    );
}
