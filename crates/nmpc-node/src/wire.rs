//! The pure per-tick adapters between `nmpc-core`'s stage outputs and `nmpc-msgs`' ABI v4
//! messages, and back: what the loop processes (and a monitor) do with a message besides
//! sending it. No I/O, no clock, no allocation: every function here is a plain value
//! transformation, unit-tested below (round trips are bit-exact).

use nmpc_core::gate::{Applied, Reject};
use nmpc_core::njoint::{CommandOut, JointVector, State};
use nmpc_core::safe::{PlantMode, SafeOutput};
use nmpc_core::{Row, Scenario};
use nmpc_msgs::{
    to_flag, Command, CommandStatus, Control, ControlCommand, Estimate, EstimateStatus, Header,
    HoldReason, JointVec, Measurement, PlantState, TickKind, Truth, MAX_JOINTS, NO_SEQ,
};

const _: () = assert!(
    nmpc_core::njoint::MAX_JOINTS == MAX_JOINTS,
    "the model's capacity is the ABI's"
);

/// The first `n` joints of a model's vector (of the capacity) as the ABI's joint vector.
#[inline]
pub fn joints(v: &JointVector, n: usize) -> JointVec {
    JointVec::from_slice(&v.as_slice()[..n.min(MAX_JOINTS)]).unwrap_or(JointVec::zeros(0))
}

/// The ABI's joint vector as the model's (entries past `n` zero), `None` unless it holds
/// exactly `n` joints.
#[inline]
pub fn vector(v: &JointVec, n: usize) -> Option<JointVector> {
    (v.len() == n).then(|| {
        let mut x = JointVector::zeros();
        x.as_mut_slice()[..n].copy_from_slice(v.as_slice());
        x
    })
}

/// Like [`vector`], and `None` as well when an entry is NaN or infinite.
#[inline]
pub fn finite_vector(v: &JointVec, n: usize) -> Option<JointVector> {
    vector(v, n).filter(|x| x.iter().all(|e| e.is_finite()))
}

/// What the plant applied over one period: the input of the next measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AppliedTick {
    /// The torque integrated, N m.
    pub u: JointVector,
    /// The eta^ that came with it, N m.
    pub eta: JointVector,
    /// `seq` of the command whose torque it is ([`NO_SEQ`] before any was applied).
    pub seq: u64,
    /// True when it was a hold rather than command `k` itself.
    pub held: bool,
    /// Normal, holding or safe.
    pub mode: PlantMode,
    /// Consecutive ticks without a valid command up to this one.
    pub streak: u32,
}

impl AppliedTick {
    /// Before tick 0: nothing applied yet (zeros, [`NO_SEQ`], not a hold).
    pub fn none() -> Self {
        Self {
            u: JointVector::zeros(),
            eta: JointVector::zeros(),
            seq: NO_SEQ,
            held: false,
            mode: PlantMode::Normal,
            streak: 0,
        }
    }

    /// What tick `k` applied, from the gate's verdict and the seq applied before it: `k` when
    /// command `k` itself went through, the previous seq on a hold.
    pub fn after_gate(k: u64, applied: &Applied<MAX_JOINTS>, previous_seq: u64) -> Self {
        Self {
            u: applied.u,
            eta: applied.eta,
            seq: if applied.held.is_none() {
                k
            } else {
                previous_seq
            },
            held: applied.held.is_some(),
            mode: if applied.held.is_none() {
                PlantMode::Normal
            } else {
                PlantMode::Holding
            },
            streak: 0,
        }
    }

    /// What tick `k` applied after the gate and the safe-state supervisor: the supervisor's
    /// torque (the gate's, or the safe torque) and its mode.
    pub fn after_safety(
        k: u64,
        gate: &Applied<MAX_JOINTS>,
        safe: &SafeOutput<MAX_JOINTS>,
        previous_seq: u64,
    ) -> Self {
        Self {
            u: safe.u,
            eta: safe.eta,
            mode: safe.mode,
            streak: safe.streak,
            ..Self::after_gate(k, gate, previous_seq)
        }
    }

    /// `u + eta^`, the torque the observer's model sees.
    #[inline]
    pub fn u_eta(&self) -> JointVector {
        self.u + self.eta
    }
}

/// The [`HoldReason`] of the gate's verdict.
#[inline]
pub fn hold_reason(held: Option<Reject>) -> HoldReason {
    match held {
        None => HoldReason::Applied,
        Some(Reject::Missing) => HoldReason::Missing,
        Some(Reject::NotFinite) => HoldReason::NotFinite,
        Some(Reject::OutOfRange) => HoldReason::OutOfRange,
        Some(Reject::Stale) => HoldReason::Stale,
        Some(Reject::Rejected) => HoldReason::Rejected,
        Some(Reject::Skipped) => HoldReason::Skipped,
    }
}

/// The ABI's [`PlantState`] of a [`PlantMode`].
#[inline]
pub fn plant_state(mode: PlantMode) -> PlantState {
    match mode {
        PlantMode::Normal => PlantState::Normal,
        PlantMode::Holding => PlantState::Holding,
        PlantMode::Safe => PlantState::Safe,
    }
}

/// Measurement `k`: `y_k` and what was applied over `[t_{k-1}, t_k)` (`prev`;
/// [`AppliedTick::none`] at `k = 0`). `publish_time_ns` is stamped by the publisher.
#[inline]
pub fn measurement(
    k: u64,
    sample_time_ns: u64,
    y: &JointVector,
    prev: &AppliedTick,
    n: usize,
) -> Measurement {
    Measurement {
        header: Header::new(k, sample_time_ns),
        y: joints(y, n),
        applied_u: joints(&prev.u, n),
        applied_eta: joints(&prev.eta, n),
        applied_seq: prev.seq,
        torque_held: to_flag(prev.held),
        plant_state: plant_state(prev.mode) as u32,
    }
}

/// Why an incoming loop message was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalid {
    /// A joint array does not hold exactly the arm's n joints.
    WrongJointCount,
    /// An entry is NaN or infinite.
    NotFinite,
    /// A measured angle is beyond the safety's `measurement_limit_rad`.
    OutOfRange,
}

/// What the observer needs from measurement `k`: `y_k` and `u_{k-1} + eta^_{k-1}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserverInput {
    /// `y_k`, rad.
    pub y: JointVector,
    /// The applied `u + eta^` over `[t_{k-1}, t_k)`, N m.
    pub u_eta: JointVector,
}

fn checked(v: &JointVec, n: usize) -> Result<JointVector, Invalid> {
    let x = vector(v, n).ok_or(Invalid::WrongJointCount)?;
    if x.iter().all(|e| e.is_finite()) {
        Ok(x)
    } else {
        Err(Invalid::NotFinite)
    }
}

/// Validates measurement `k` (joint counts, finite values) and extracts the observer's input.
#[inline]
pub fn observer_input(m: &Measurement, n: usize) -> Result<ObserverInput, Invalid> {
    let y = checked(&m.y, n)?;
    let u = checked(&m.applied_u, n)?;
    let eta = checked(&m.applied_eta, n)?;
    Ok(ObserverInput { y, u_eta: u + eta })
}

/// Like [`observer_input`], and rejects a measured angle beyond `limit_rad` as out of range.
#[inline]
pub fn observer_input_within(
    m: &Measurement,
    limit_rad: f64,
    n: usize,
) -> Result<ObserverInput, Invalid> {
    let input = observer_input(m, n)?;
    if input.y.iter().any(|y| y.abs() > limit_rad) {
        return Err(Invalid::OutOfRange);
    }
    Ok(input)
}

/// The applied `u + eta^` of a measurement, when it is readable (the observer's prediction
/// input when `y` itself is rejected).
#[inline]
pub fn applied_u_eta(m: &Measurement, n: usize) -> Option<JointVector> {
    Some(checked(&m.applied_u, n).ok()? + checked(&m.applied_eta, n).ok()?)
}

/// Estimate `k` from the observer state after the update of tick `k` (a normal, corrected
/// one; see [`estimate_with`]).
#[inline]
pub fn estimate(
    k: u64,
    sample_time_ns: u64,
    x: &State,
    measurement_received_ns: u64,
    compute_ns: u64,
    n: usize,
) -> Estimate {
    estimate_with(
        k,
        sample_time_ns,
        x,
        (measurement_received_ns, compute_ns),
        EstimateStatus::Corrected,
        0,
        n,
    )
}

/// Estimate `k` with its status and the measurements missing just before it (times: when
/// the measurement was received and the compute time, ns).
#[inline]
pub fn estimate_with(
    k: u64,
    sample_time_ns: u64,
    x: &State,
    (measurement_received_ns, compute_ns): (u64, u64),
    status: EstimateStatus,
    missed: u32,
    n: usize,
) -> Estimate {
    Estimate {
        header: Header::new(k, sample_time_ns),
        qhat: joints(&x.q, n),
        vhat: joints(&x.v, n),
        measurement_received_ns,
        measurement_published_ns: 0,
        compute_ns,
        status: status as u32,
        missed,
        applied_seq: NO_SEQ,
    }
}

/// Validates estimate `k` and extracts `x^_k`.
#[inline]
pub fn observer_state(e: &Estimate, n: usize) -> Result<State, Invalid> {
    Ok(State {
        q: checked(&e.qhat, n)?,
        v: checked(&e.vhat, n)?,
    })
}

/// Command `k` from the controller stage's output for tick `k`.
#[inline]
pub fn command(
    k: u64,
    sample_time_ns: u64,
    out: &CommandOut,
    estimate_received_ns: u64,
    compute_ns: u64,
    n: usize,
) -> Command {
    let mut c = Command {
        header: Header::new(k, sample_time_ns),
        u: joints(&out.torque.u, n),
        eta: joints(&out.eta, n),
        clipped_mask: 0,
        status: CommandStatus::Valid as u32,
        estimate_received_ns,
        compute_ns,
    };
    for (i, &clipped) in out.torque.clipped.iter().enumerate().take(n) {
        c.set_clipped(i, clipped);
    }
    c
}

/// Command `k` that says estimate `k` was rejected (`status` stale or invalid): zero torque
/// and eta^, never to be applied (the plant holds with [`HoldReason::Rejected`]).
#[inline]
pub fn rejected_command(
    k: u64,
    sample_time_ns: u64,
    status: CommandStatus,
    estimate_received_ns: u64,
    n: usize,
) -> Command {
    Command {
        header: Header::new(k, sample_time_ns),
        u: JointVec::zeros(n),
        eta: JointVec::zeros(n),
        clipped_mask: 0,
        status: status as u32,
        estimate_received_ns,
        compute_ns: 0,
    }
}

/// The plant's judgement of command `k` before its values: it must be of tick `k`
/// (`sample_time_ns`), published no earlier than measurement `k` (`not_before_ns`: a command
/// cannot answer a measurement it predates), and marked valid by the controller. Then its
/// `(u, eta^)` go to the gate, which judges finiteness and range; a wrong joint count reads as
/// not finite.
#[inline]
pub fn judge_command(
    c: &Command,
    sample_time_ns: u64,
    not_before_ns: u64,
    n: usize,
) -> Result<(JointVector, JointVector), Reject> {
    if !c.status().is_valid() {
        return Err(Reject::Rejected);
    }
    if c.header.tick_kind() != Some(TickKind::Tick) {
        // A warm-up round's answer (or an unknown kind) never drives the arm.
        return Err(Reject::Stale);
    }
    if c.header.sample_time_ns != sample_time_ns || c.header.publish_time_ns < not_before_ns {
        return Err(Reject::Stale);
    }
    gate_input(c, n).ok_or(Reject::NotFinite)
}

/// The `(u, eta^)` of a command for the plant's [`CommandGate`](nmpc_core::gate::CommandGate).
/// The gate itself judges finiteness and range; a command with the wrong joint count cannot
/// be judged and reads as `None` (the gate then holds, as for a missing command).
#[inline]
pub fn gate_input(c: &Command, n: usize) -> Option<(JointVector, JointVector)> {
    Some((vector(&c.u, n)?, vector(&c.eta, n)?))
}

/// The plant's timing of one tick (all `CLOCK_MONOTONIC` ns; see [`Truth`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TickTiming {
    /// When the plant woke for the tick.
    pub wake_ns: u64,
    /// How late it woke (0 in lockstep).
    pub wake_lateness_ns: u64,
    /// When measurement `k` was published.
    pub measurement_published_ns: u64,
    /// When command `k` was received (0 when it was not).
    pub command_received_ns: u64,
    /// The plant's integration time.
    pub integration_ns: u64,
}

/// Everything the plant knows about tick `k` once it has integrated it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantTick {
    /// `q(t_k)`: the true angles before integrating tick `k`.
    pub q: JointVector,
    /// `q'(t_k)`.
    pub qdot: JointVector,
    /// What was applied over `[t_k, t_{k+1})`.
    pub applied: AppliedTick,
    /// Why it was held, if it was.
    pub hold: HoldReason,
    /// `b(t_k)`, held over the same interval.
    pub disturbance: JointVector,
    /// The plant's timing of the tick.
    pub timing: TickTiming,
}

/// Truth `k`: the state before integrating tick `k`, what was applied over `[t_k, t_{k+1})`,
/// `b(t_k)`, the timing, and whether command `k` missed its deadline (a missing command, or a
/// skipped tick, whose header says [`TickKind::Skipped`]; an invalid command is a hold with
/// its own [`HoldReason`]).
#[inline]
pub fn truth(k: u64, sample_time_ns: u64, tick: &PlantTick, n: usize) -> Truth {
    let timing = &tick.timing;
    let kind = if tick.hold == HoldReason::Skipped {
        TickKind::Skipped
    } else {
        TickKind::Tick
    };
    Truth {
        header: Header::of_kind(k, sample_time_ns, kind),
        q: joints(&tick.q, n),
        qdot: joints(&tick.qdot, n),
        applied_u: joints(&tick.applied.u, n),
        disturbance: joints(&tick.disturbance, n),
        applied_eta: joints(&tick.applied.eta, n),
        applied_seq: tick.applied.seq,
        wake_ns: timing.wake_ns,
        wake_lateness_ns: timing.wake_lateness_ns,
        measurement_published_ns: timing.measurement_published_ns,
        command_received_ns: timing.command_received_ns,
        integration_ns: timing.integration_ns,
        deadline_miss: to_flag(matches!(
            tick.hold,
            HoldReason::Missing | HoldReason::Skipped
        )),
        hold_reason: tick.hold as u32,
        plant_state: plant_state(tick.applied.mode) as u32,
        invalid_streak: tick.applied.streak,
    }
}

/// The recorded row of tick `k` (docs/design.md section 5) from truth `k` and estimate `k`:
/// `t_k = time_of(k)` and the reference at `t_k` from the scenario, `q, q'` and the applied
/// `u, eta^` from the truth, `q^, v^` from the estimate. `None` when the two are not of the
/// same tick or a joint array has the wrong count.
pub fn row(s: &Scenario, truth: &Truth, estimate: &Estimate) -> Option<Row<MAX_JOINTS>> {
    let k = truth.header.seq;
    if estimate.header.seq != k {
        return None;
    }
    let n = s.joints();
    let t = s.time_of(k);
    let r = s.reference_at(t);
    Some(Row {
        t,
        q: vector(&truth.q, n)?,
        dq: vector(&truth.qdot, n)?,
        qhat: vector(&estimate.qhat, n)?,
        dqhat: vector(&estimate.vhat, n)?,
        qr: r.q,
        dqr: r.dq,
        u: vector(&truth.applied_u, n)?,
        eta: vector(&truth.applied_eta, n)?,
    })
}

/// What a [`Control`] message asks a follower to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlEvent {
    /// The run starts.
    Start,
    /// The plant stopped after `n_ticks` ticks.
    Stop {
        /// Ticks completed.
        n_ticks: u64,
    },
    /// The run failed after `n_ticks` ticks.
    Abort {
        /// Ticks completed.
        n_ticks: u64,
    },
    /// An unknown command value.
    Unknown,
}

/// Decodes a [`Control`] message.
#[inline]
pub fn control_event(c: &Control) -> ControlEvent {
    match c.command() {
        Ok(ControlCommand::Start) => ControlEvent::Start,
        Ok(ControlCommand::Stop) => ControlEvent::Stop { n_ticks: c.n_ticks },
        Ok(ControlCommand::Abort) => ControlEvent::Abort { n_ticks: c.n_ticks },
        Err(_) => ControlEvent::Unknown,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::gate::CommandGate;
    use nmpc_core::njoint::{pad, RefPoint, Torque};

    /// The paper's two joints.
    const N: usize = 2;

    fn v(a: f64, b: f64) -> JointVector {
        pad(&nmpc_core::Vector::<2>::new(a, b))
    }

    fn same(a: &JointVector, b: &JointVector) -> bool {
        a.iter()
            .zip(b.iter())
            .all(|(x, y)| x.to_bits() == y.to_bits())
    }

    #[test]
    fn joint_vectors_round_trip_bit_exact() {
        for x in [
            v(1.0 / 3.0, -2.7e7),
            v(-0.0, 5e-324),
            v(f64::MAX, f64::MIN_POSITIVE),
        ] {
            let j = joints(&x, N);
            assert_eq!(j.len(), N);
            assert!(same(&vector(&j, N).unwrap(), &x));
        }
        assert_eq!(vector(&JointVec::from([1.0, 2.0, 3.0]), N), None);
        assert_eq!(vector(&JointVec::zeros(1), N), None);
        assert_eq!(finite_vector(&JointVec::from([1.0, f64::NAN]), N), None);
        assert_eq!(
            finite_vector(&JointVec::from([1.0, 2.0]), N),
            Some(v(1.0, 2.0))
        );
        // Seven joints of the capacity, the others 0.
        let seven = JointVector::from_fn(|i, _| if i < 7 { i as f64 + 0.5 } else { 0.0 });
        let j = joints(&seven, 7);
        assert_eq!(j.len(), 7);
        assert!(same(&vector(&j, 7).unwrap(), &seven));
        assert_eq!(vector(&j, 6), None);
    }

    #[test]
    fn measurement_zero_carries_nothing_applied() {
        let m = measurement(0, 0, &v(0.0, 0.0), &AppliedTick::none(), N);
        assert_eq!(m.header.seq, 0);
        assert_eq!(m.applied_seq, NO_SEQ);
        assert!(!m.is_hold());
        assert_eq!(m.applied_u.as_slice(), &[0.0, 0.0]);
        assert_eq!(m.applied_eta.as_slice(), &[0.0, 0.0]);
        let input = observer_input(&m, N).unwrap();
        assert_eq!(input.u_eta, v(0.0, 0.0));
    }

    #[test]
    fn measurement_round_trips_what_the_plant_applied() {
        let prev = AppliedTick {
            u: v(2.7e7, -1.5),
            eta: v(0.25, 1.0 / 7.0),
            seq: 41,
            held: true,
            mode: PlantMode::Normal,
            streak: 0,
        };
        let y = v(0.1 + 0.2, -1e-9);
        let m = measurement(42, 4_200_000, &y, &prev, N);
        assert_eq!((m.header.seq, m.header.sample_time_ns), (42, 4_200_000));
        assert_eq!(m.applied_seq, 41);
        assert!(m.is_hold());
        let input = observer_input(&m, N).unwrap();
        assert!(same(&input.y, &y));
        // The same additions as the simulation's `u + eta` (bit-exact).
        assert!(same(&input.u_eta, &prev.u_eta()));
        assert!(same(&input.u_eta, &(prev.u + prev.eta)));
    }

    #[test]
    fn invalid_measurements_are_named() {
        let mut m = measurement(1, 0, &v(0.0, 0.0), &AppliedTick::none(), N);
        m.y[1] = f64::INFINITY;
        assert_eq!(observer_input(&m, N), Err(Invalid::NotFinite));
        m.y = JointVec::from([0.0]);
        assert_eq!(observer_input(&m, N), Err(Invalid::WrongJointCount));
        let mut m = measurement(1, 0, &v(0.0, 0.0), &AppliedTick::none(), N);
        m.applied_eta[0] = f64::NAN;
        assert_eq!(observer_input(&m, N), Err(Invalid::NotFinite));
    }

    #[test]
    fn estimate_round_trips() {
        let x = State {
            q: v(0.1, 0.1),
            v: v(-3.0e3, 1.0 / 3.0),
        };
        let e = estimate(7, 700_000, &x, 123, 456, N);
        assert_eq!((e.header.seq, e.header.sample_time_ns), (7, 700_000));
        assert_eq!((e.measurement_received_ns, e.compute_ns), (123, 456));
        let back = observer_state(&e, N).unwrap();
        assert!(same(&back.q, &x.q) && same(&back.v, &x.v));
        let mut bad = e;
        bad.vhat[0] = f64::NAN;
        assert_eq!(observer_state(&bad, N), Err(Invalid::NotFinite));
        bad.qhat = JointVec::zeros(3);
        assert_eq!(observer_state(&bad, N), Err(Invalid::WrongJointCount));
    }

    #[test]
    fn command_round_trips_with_its_clip_mask() {
        let r = RefPoint {
            q: v(0.0, 0.0),
            dq: v(1.0, 0.8),
            ddq: v(0.0, 0.0),
        };
        let out = CommandOut {
            torque: Torque {
                u: v(500.0, -12.5),
                clipped: std::array::from_fn(|i| i == 0),
            },
            eta: v(10.0, 1e-7),
            reference: r,
        };
        let c = command(3, 300_000, &out, 11, 22, N);
        assert_eq!(c.header.seq, 3);
        assert!(c.is_clipped(0) && !c.is_clipped(1));
        assert_eq!(c.clipped_mask, 1);
        assert_eq!((c.estimate_received_ns, c.compute_ns), (11, 22));
        let (u, eta) = gate_input(&c, N).unwrap();
        assert!(same(&u, &out.torque.u) && same(&eta, &out.eta));
        let mut bad = c;
        bad.u = JointVec::from([1.0]);
        assert_eq!(gate_input(&bad, N), None);
    }

    #[test]
    fn applied_tick_follows_the_gate() {
        let mut gate = CommandGate::<MAX_JOINTS>::new(1e8, None);
        let (u, eta) = (v(1.0, 2.0), v(0.5, 0.25));
        let a0 = gate.apply(Some((&u, &eta)));
        let t0 = AppliedTick::after_gate(0, &a0, NO_SEQ);
        assert_eq!((t0.seq, t0.held, t0.u, t0.eta), (0, false, u, eta));
        assert_eq!(hold_reason(a0.held), HoldReason::Applied);
        // Tick 1 is missing: tick 0's torque is held, with its seq.
        let a1 = gate.apply(None);
        let t1 = AppliedTick::after_gate(1, &a1, t0.seq);
        assert_eq!((t1.seq, t1.held, t1.u, t1.eta), (0, true, u, eta));
        assert_eq!(hold_reason(a1.held), HoldReason::Missing);
        let nan = v(f64::NAN, 0.0);
        let a2 = gate.apply(Some((&nan, &eta)));
        assert_eq!(hold_reason(a2.held), HoldReason::NotFinite);
        let huge = v(2e8, 0.0);
        assert_eq!(
            hold_reason(gate.apply(Some((&huge, &eta))).held),
            HoldReason::OutOfRange
        );
        // Nothing applied yet and the first command missing: zeros with NO_SEQ.
        let mut fresh = CommandGate::<MAX_JOINTS>::new(1e8, None);
        let t = AppliedTick::after_gate(0, &fresh.apply(None), NO_SEQ);
        assert_eq!((t.seq, t.held, t.u), (NO_SEQ, true, v(0.0, 0.0)));
    }

    #[test]
    fn truth_flags_only_a_missing_command_as_a_deadline_miss() {
        let applied = AppliedTick {
            u: v(1.0, 2.0),
            eta: v(3.0, 4.0),
            seq: 9,
            held: true,
            mode: PlantMode::Normal,
            streak: 0,
        };
        let timing = TickTiming {
            wake_ns: 1,
            wake_lateness_ns: 2,
            measurement_published_ns: 3,
            command_received_ns: 0,
            integration_ns: 5,
        };
        let mut tick = PlantTick {
            q: v(0.5, 0.6),
            qdot: v(0.7, 0.8),
            applied,
            hold: HoldReason::Missing,
            disturbance: v(10.0, 10.0),
            timing,
        };
        let t = truth(10, 1_000_000, &tick, N);
        assert!(t.is_miss());
        assert_eq!(HoldReason::from_u32(t.hold_reason), HoldReason::Missing);
        assert_eq!(t.applied_seq, 9);
        assert_eq!(t.disturbance.as_slice(), &[10.0, 10.0]);
        assert_eq!(t.applied_eta.as_slice(), &[3.0, 4.0]);
        assert_eq!(
            (t.wake_ns, t.wake_lateness_ns, t.measurement_published_ns),
            (1, 2, 3)
        );
        assert_eq!((t.command_received_ns, t.integration_ns), (0, 5));
        for (hold, miss) in [
            (HoldReason::Applied, false),
            (HoldReason::NotFinite, false),
            (HoldReason::OutOfRange, false),
        ] {
            tick.hold = hold;
            let t = truth(0, 0, &tick, N);
            assert_eq!(t.is_miss(), miss);
            assert_eq!(HoldReason::from_u32(t.hold_reason), hold);
        }
    }

    #[test]
    fn rows_come_from_truth_estimate_and_the_scenario() {
        let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap();
        let k = 1234;
        let applied = AppliedTick {
            u: v(1.0, 2.0),
            eta: v(3.0, 4.0),
            seq: k,
            held: false,
            mode: PlantMode::Normal,
            streak: 0,
        };
        let tick = PlantTick {
            q: v(0.5, 0.6),
            qdot: v(0.7, 0.8),
            applied,
            hold: HoldReason::Applied,
            disturbance: v(0.0, 0.0),
            timing: TickTiming::default(),
        };
        let tr = truth(k, k * 100_000, &tick, N);
        let x = State {
            q: v(0.51, 0.61),
            v: v(0.71, 0.81),
        };
        let est = estimate(k, k * 100_000, &x, 0, 0, N);
        let row = row(&s, &tr, &est).unwrap();
        let t = s.time_of(k);
        assert_eq!(row.t.to_bits(), t.to_bits());
        let r = s.reference_at(t);
        assert!(same(&row.qr, &r.q) && same(&row.dqr, &r.dq));
        assert!(same(&row.q, &v(0.5, 0.6)) && same(&row.dq, &v(0.7, 0.8)));
        assert!(same(&row.qhat, &x.q) && same(&row.dqhat, &x.v));
        assert!(same(&row.u, &applied.u) && same(&row.eta, &applied.eta));
        let other = estimate(k + 1, 0, &x, 0, 0, N);
        assert!(super::row(&s, &tr, &other).is_none());
    }

    #[test]
    fn control_events() {
        use nmpc_msgs::TimingMode;
        let start = Control::start(0, TimingMode::Realtime, 1, 100_000, 5);
        assert_eq!(control_event(&start), ControlEvent::Start);
        let mut stop = Control::stop(1, ControlCommand::Stop);
        stop.n_ticks = 5;
        assert_eq!(control_event(&stop), ControlEvent::Stop { n_ticks: 5 });
        let mut abort = Control::stop(1, ControlCommand::Abort);
        abort.n_ticks = 2;
        assert_eq!(control_event(&abort), ControlEvent::Abort { n_ticks: 2 });
        abort.command = 99;
        assert_eq!(control_event(&abort), ControlEvent::Unknown);
    }
}
