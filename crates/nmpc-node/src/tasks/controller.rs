//! The controller's task (docs/processes.md step 5): estimate `k` -> command `k` with
//! [`ControllerStage`] (the disturbance estimator, eqs. (40)-(46), and the analytic NMPC
//! law, eq. (25) of the paper), rejecting invalid and (realtime) stale estimates, freezing
//! the estimator when the plant did not apply the previous command, and resuming a
//! restarted controller from the eta^ the plant last applied.

use nmpc_core::faults::TickFaults;
use nmpc_core::njoint::{ControllerStage, JointVector, LoopArm, State};
use nmpc_core::Scenario;
use nmpc_msgs::{Command, CommandStatus, Control, Estimate, Measurement, TimingMode};

use super::{Clock, Step};
use crate::wire;
use crate::{Injected, InjectedCounts};
use nmpc_core::seqs::{Accept, SeqTracker};

/// The controller's per-tick work, a pure function of its state, the estimate, the plant's
/// `Start`, the newest measurement (a restart's resume) and the clock.
#[derive(Clone)]
pub struct ControllerTask<'s> {
    scenario: &'s Scenario,
    stage: ControllerStage<LoopArm>,
    /// The arm's joint count n.
    n: usize,
    seq: SeqTracker,
    /// Restarted and not yet resumed.
    resume_pending: bool,
    /// The controller's own delay, drop and corrupt faults.
    faults: TickFaults,
    /// Fault counters: delayed, dropped, corrupted ticks.
    pub injected: InjectedCounts,
    /// Estimates rejected: stale, invalid.
    pub rejected: [u64; 2],
    /// How the resume went: the measurement seq it resumed from (None: none was there, the
    /// estimator started from zero).
    pub resumed_from: Option<Option<u64>>,
    /// Ticks whose estimator update was frozen because the plant had not applied the
    /// previous command.
    pub frozen: u64,
    /// The run's timing mode when known from the start ([`ControllerTask::with_mode`]);
    /// else the plant's `Start` says it.
    mode: Option<TimingMode>,
}

impl<'s> ControllerTask<'s> {
    pub fn new(scenario: &'s Scenario, faults: TickFaults, restarted: bool) -> Self {
        Self {
            scenario,
            stage: scenario
                .controller_stage()
                .expect("a validated scenario's estimator has a diagonal L"),
            n: scenario.joints(),
            seq: SeqTracker::unbounded(),
            resume_pending: restarted,
            faults,
            injected: InjectedCounts::default(),
            rejected: [0; 2],
            resumed_from: None,
            frozen: 0,
            mode: None,
        }
    }

    /// The task of a run whose timing mode is known from the start (the process's `--mode`):
    /// a stale estimate is judged by it and the scenario's period from the first estimate
    /// on, also before the plant's `Start` reaches the controller (a respawned one gets it
    /// only when iceoryx2 hands it the control topic's history, some ticks later).
    pub fn with_mode(mut self, mode: TimingMode) -> Self {
        self.mode = Some(mode);
        self
    }

    /// A warm-up round: the controller's update on a copy of its stage (its state does not
    /// change), answered with a command of the same round.
    fn warm_up(&self, e: &Estimate, received_ns: u64) -> Step<Command> {
        let mut copy = self.stage.clone();
        let x = wire::observer_state(e, self.n).unwrap_or(State {
            q: JointVector::zeros(),
            v: JointVector::zeros(),
        });
        let out = copy.update(0, 0.0, &x);
        let mut output = wire::command(e.header.seq, 0, &out, received_ns, 0, self.n);
        output.header.kind = e.header.kind;
        Step::WarmUp(output)
    }

    /// Estimate `k` -> command `k`. `start` is the plant's `Control::start` (t0, h, mode);
    /// `latest` the newest measurement (only looked at by a restarted controller, to resume);
    /// `clock` reads CLOCK_MONOTONIC ns (a parameter so that tests can fake it).
    ///
    /// - Invalid estimate (not finite, wrong joint count, an angle beyond
    ///   `safety.measurement_limit_rad`): rejected, command `k` says so
    ///   (`status = InvalidEstimate`, zero torque; the plant holds).
    /// - Stale estimate (realtime: received more than `safety.stale_estimate_ticks` periods
    ///   after the plant published measurement `k`, e.g. a backlog after the observer was
    ///   stopped): rejected the same
    ///   way (`status = StaleEstimate`). A rejected estimate does not update the estimator:
    ///   the integral state is frozen over the outage (no wind-up from errors the controller
    ///   could not act on).
    /// - A restarted controller resumes its estimator from the `eta^` (and `u`) that the
    ///   newest measurement says the plant applied, with the current estimate's errors, so
    ///   the integral state is carried over (`ControllerStage::resume`); its first command
    ///   says `Resumed`.
    pub fn step(
        &mut self,
        e: &Estimate,
        received_ns: u64,
        start: Option<&Control>,
        latest: Option<&Measurement>,
        clock: &mut impl Clock,
    ) -> Step<Command> {
        if e.header.is_warm_up() {
            return self.warm_up(e, received_ns);
        }
        if !e.header.is_run_tick() {
            return Step::Invalid;
        }
        let k = e.header.seq;
        let missed = match self.seq.accept(k) {
            Accept::New { missed } => missed,
            // A duplicate or an older sample (never beyond the range: the stream is unbounded).
            _ => return Step::Stale,
        };
        if e.header.is_skipped() {
            // The plant ran tick k without awaiting a command: nothing to compute, nothing to
            // integrate (its torque was not this controller's). A command that says so goes
            // out for the record, so that every tick has its command on the topic.
            let mut c = wire::rejected_command(
                k,
                e.header.sample_time_ns,
                CommandStatus::SkippedTick,
                received_ns,
                self.n,
            );
            c.header.kind = e.header.kind;
            return Step::Record(c);
        }
        let n = self.n;
        let reject = |status: CommandStatus| Step::Publish {
            output: wire::rejected_command(k, e.header.sample_time_ns, status, received_ns, n),
            compute_ns: 0,
            missed,
        };
        let limit = self.scenario.safety.measurement_limit_rad;
        let x = match wire::observer_state(e, n) {
            Ok(x) if x.q.iter().all(|q| q.abs() <= limit) => x,
            _ => {
                self.rejected[1] += 1;
                return reject(CommandStatus::InvalidEstimate);
            }
        };
        let realtime = match self.mode {
            Some(m) => m == TimingMode::Realtime,
            None => start.is_some_and(|c| c.mode() == Ok(TimingMode::Realtime)),
        };
        if realtime && e.measurement_published_ns != 0 {
            // The age of the estimate's input: since the plant published measurement k (not
            // since t0 + k h, which a plant catching up after a late wake-up is behind too).
            let period = start.map_or_else(|| self.scenario.period_ns(), |c| c.period_ns);
            let limit = u64::from(self.scenario.safety.stale_estimate_ticks).saturating_mul(period);
            if received_ns.saturating_sub(e.measurement_published_ns) > limit {
                self.rejected[0] += 1;
                return reject(CommandStatus::StaleEstimate);
            }
        }
        let begin = clock.now_ns();
        let t_k = self.scenario.time_of(k);
        let mut status = CommandStatus::Valid;
        if self.resume_pending {
            let applied = latest.and_then(|m| {
                Some((
                    m.header.seq,
                    wire::finite_vector(&m.applied_u, n)?,
                    wire::finite_vector(&m.applied_eta, n)?,
                ))
            });
            if let Some((seq, u, eta)) = applied {
                self.stage.resume(t_k, &x, &u, &eta);
                self.resumed_from = Some(Some(seq));
            } else {
                self.resumed_from = Some(None);
            }
            self.resume_pending = false;
            status = CommandStatus::Resumed;
        }
        // Whether the plant applied this controller's command k - 1 over [t_{k-1}, t_k): when
        // it did not (a miss, a skipped tick, the safe state), the estimator does not integrate.
        let previous_applied = k == 0 || e.applied_seq == k - 1;
        if !previous_applied {
            self.frozen += 1;
        }
        let out = self.stage.update_after(k, t_k, &x, previous_applied);
        let mut output = wire::command(k, e.header.sample_time_ns, &out, received_ns, 0, n);
        output.status = status as u32;
        let injected = crate::inject(
            &self.faults,
            k,
            &mut self.injected,
            |v| output.u[0] = v,
            clock,
        );
        if injected == Injected::Withhold {
            return Step::Withheld;
        }
        let compute_ns = clock.now_ns().saturating_sub(begin);
        output.compute_ns = compute_ns;
        Step::Publish {
            output,
            compute_ns,
            missed,
        }
    }
}

impl ControllerTask<'_> {
    /// True while a restarted controller has not resumed: it wants the newest measurement
    /// (what the plant applied) with its first estimate.
    pub fn wants_applied(&self) -> bool {
        self.resume_pending
    }

    /// What the task did, for the process's summary line.
    pub fn summary(&self) -> String {
        let resumed = match self.resumed_from {
            None => String::new(),
            Some(Some(seq)) => format!("; resumed the estimator from measurement {seq}"),
            Some(None) => {
                "; restarted without a measurement to resume from: the estimator started from zero"
                    .into()
            }
        };
        format!(
            "estimates rejected: stale {} invalid {}; estimator frozen {} tick(s) (previous command not applied); faults injected: {}{resumed}",
            self.rejected[0], self.rejected[1], self.frozen, self.injected,
        )
    }
}

impl super::FollowerTask for ControllerTask<'_> {
    type In = Estimate;
    type Out = Command;
    const ROLE: nmpc_core::Role = nmpc_core::Role::Controller;

    fn step(
        &mut self,
        input: &Estimate,
        received_ns: u64,
        start: Option<&Control>,
        applied: Option<&Measurement>,
        clock: &mut impl Clock,
    ) -> Step<Command> {
        ControllerTask::step(self, input, received_ns, start, applied, clock)
    }

    fn wants_applied(&self) -> bool {
        ControllerTask::wants_applied(self)
    }

    fn faults_mut(&mut self) -> &mut TickFaults {
        &mut self.faults
    }

    fn restart_note(&self) -> &'static str {
        "resuming the estimator from the plant's applied eta^"
    }

    fn summary(&self) -> String {
        ControllerTask::summary(self)
    }
}

#[cfg(test)]
mod tests {
    /// A two-link vector of the capacity.
    fn v2(a: f64, b: f64) -> nmpc_core::njoint::JointVector {
        nmpc_core::njoint::pad(&nmpc_core::Vector::<2>::new(a, b))
    }
    use super::*;
    use crate::wire::AppliedTick;
    use nmpc_core::Role;

    fn fake_clock() -> impl FnMut() -> u64 {
        let mut t = 0;
        move || {
            t += 100;
            t
        }
    }

    /// An estimate whose measurement says the plant applied command k - 1 (every command of
    /// these tests was applied, unless a test says otherwise).
    fn applied(mut e: Estimate) -> Estimate {
        e.applied_seq = e.header.seq.checked_sub(1).unwrap_or(nmpc_msgs::NO_SEQ);
        e
    }

    fn x(a: f64) -> nmpc_core::njoint::State {
        nmpc_core::njoint::State {
            q: v2(0.1 + a, 0.1 - a),
            v: v2(a, 2.0 * a),
        }
    }

    #[test]
    fn steps_like_the_stage_at_t_k_from_the_tick_index() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = ControllerTask::new(&s, TickFaults::none(), false);
        let mut reference = s.controller_stage().unwrap();
        for k in 0..4u64 {
            // A header time that disagrees with k h: the controller must not use it.
            let e = applied(wire::estimate(k, 12_345 + k, &x(1e-3 * k as f64), 9, 0, 2));
            let Step::Publish { output, missed, .. } =
                c.step(&e, 77, None, None, &mut fake_clock())
            else {
                panic!("tick {k} not handled");
            };
            let out = reference.update(k, s.time_of(k), &x(1e-3 * k as f64));
            let (u, eta) = wire::gate_input(&output, 2).unwrap();
            assert_eq!(u.map(f64::to_bits), out.torque.u.map(f64::to_bits));
            assert_eq!(eta.map(f64::to_bits), out.eta.map(f64::to_bits));
            assert_eq!(output.header.seq, k);
            assert_eq!(output.header.sample_time_ns, 12_345 + k);
            assert_eq!((output.estimate_received_ns, output.compute_ns), (77, 100));
            assert_eq!(missed, 0);
        }
    }

    #[test]
    fn clip_mask_and_skips() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = ControllerTask::new(&s, TickFaults::none(), false);
        let e0 = applied(wire::estimate(0, 0, &x(0.0), 0, 0, 2));
        let Step::Publish { output, .. } = c.step(&e0, 0, None, None, &mut fake_clock()) else {
            panic!("tick 0 not handled");
        };
        // No torque limit in this scenario: nothing is ever clipped.
        assert_eq!(output.clipped_mask, 0);
        let text = nmpc_core::scenario::BUILTIN
            .iter()
            .find(|(n, _)| *n == "paper-disturbance-integral")
            .unwrap()
            .1
            .replace(
                "horizon_s = 1e-3",
                "horizon_s = 1e-3\ntorque_limit_n_m = [500.0, 1e9]",
            );
        let limited = Scenario::from_toml(&text, "limited").unwrap();
        let mut c2 = ControllerTask::new(&limited, TickFaults::none(), false);
        let Step::Publish { output, .. } = c2.step(&e0, 0, None, None, &mut fake_clock()) else {
            panic!("tick 0 not handled");
        };
        // The first torque, u_0, is about -6.3e6 N m on joint 1 and -1.9e6 N m on joint 2:
        // clipped to the limit on joint 1 only.
        assert_eq!(output.clipped_mask, 0b01, "{output:?}");
        assert_eq!(output.u[0].abs(), 500.0);
        assert_eq!(c.step(&e0, 0, None, None, &mut fake_clock()), Step::Stale);
        let mut bad = applied(wire::estimate(1, 0, &x(0.0), 0, 0, 2));
        bad.vhat[1] = f64::INFINITY;
        let Step::Publish { output, .. } = c.step(&bad, 0, None, None, &mut fake_clock()) else {
            panic!("a rejected estimate is answered");
        };
        assert_eq!(output.status(), CommandStatus::InvalidEstimate);
        assert_eq!(output.header.seq, 1);
        let e3 = applied(wire::estimate(3, 0, &x(0.0), 0, 0, 2));
        assert!(matches!(
            c.step(&e3, 0, None, None, &mut fake_clock()),
            Step::Publish { missed: 1, .. }
        ));
    }

    #[test]
    fn a_controller_that_knows_its_mode_judges_staleness_before_the_start_reaches_it() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let stale = u64::from(s.safety.stale_estimate_ticks);
        let mut e = applied(wire::estimate(5, 500_000, &x(0.0), 0, 0, 2));
        e.measurement_published_ns = 1_000_000;
        let late = 1_000_000 + stale * 100_000 + 1;
        let status =
            |c: &mut ControllerTask<'_>| match c.step(&e, late, None, None, &mut fake_clock()) {
                Step::Publish { output, .. } => output.status(),
                other => panic!("{other:?}"),
            };
        // A respawned controller before the plant's `Start` reached it: with its mode known
        // (the process's `--mode`) it rejects the stale estimate as any other tick would...
        let mut known =
            ControllerTask::new(&s, TickFaults::none(), true).with_mode(TimingMode::Realtime);
        assert_eq!(status(&mut known), CommandStatus::StaleEstimate);
        // ...and in lockstep it never does; without a mode or a `Start` it cannot tell.
        let mut lock =
            ControllerTask::new(&s, TickFaults::none(), true).with_mode(TimingMode::Lockstep);
        assert_ne!(status(&mut lock), CommandStatus::StaleEstimate);
        let mut blind = ControllerTask::new(&s, TickFaults::none(), true);
        assert_ne!(status(&mut blind), CommandStatus::StaleEstimate);
    }

    #[test]
    fn a_stale_estimate_is_rejected_and_freezes_the_estimator() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = ControllerTask::new(&s, TickFaults::none(), false);
        let mut reference = s.controller_stage().unwrap();
        let start = Control::start(0, TimingMode::Realtime, 1_000_000, 100_000, 100);
        let stale = u64::from(s.safety.stale_estimate_ticks);
        // Estimate 0 on time, estimate 1 too late, estimate 2 on time again (its measurement
        // published late, by a plant catching up: it is the age that counts, not t0 + k h).
        let published = |k: u64| 1_000_000 + k * 100_000;
        let late = published(1) + stale * 100_000 + 1;
        let caught_up = published(2) + 5_000_000;
        for (k, m_pub, received, valid) in [
            (0u64, published(0), published(0) + 30_000, true),
            (1, published(1), late, false),
            (2, caught_up, caught_up + 30_000, true),
        ] {
            let mut e = applied(wire::estimate(k, k * 100_000, &x(1e-3 * k as f64), 0, 0, 2));
            e.measurement_published_ns = m_pub;
            let Step::Publish { output, .. } =
                c.step(&e, received, Some(&start), None, &mut fake_clock())
            else {
                panic!("tick {k}");
            };
            if valid {
                let out = reference.update(k, s.time_of(k), &x(1e-3 * k as f64));
                assert_eq!(output.status(), CommandStatus::Valid);
                assert_eq!(wire::gate_input(&output, 2).unwrap().1, out.eta, "tick {k}");
            } else {
                assert_eq!(output.status(), CommandStatus::StaleEstimate);
                assert!(output.u.as_slice().iter().all(|u| *u == 0.0));
            }
        }
        assert_eq!(c.rejected, [1, 0]);
        // Lockstep never calls an estimate stale.
        let lock = Control::start(0, TimingMode::Lockstep, 0, 100_000, 100);
        let mut e = applied(wire::estimate(3, 0, &x(0.0), 0, 0, 2));
        e.measurement_published_ns = 1;
        let Step::Publish { output, .. } =
            c.step(&e, u64::MAX, Some(&lock), None, &mut fake_clock())
        else {
            panic!()
        };
        assert_eq!(output.status(), CommandStatus::Valid);
    }

    #[test]
    fn a_command_the_plant_did_not_apply_is_not_integrated_against() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = ControllerTask::new(&s, TickFaults::none(), false);
        let mut reference = s.controller_stage().unwrap();
        let eta = |step: Step<Command>| match step {
            Step::Publish { output, .. } => wire::gate_input(&output, 2).unwrap().1,
            other => panic!("{other:?}"),
        };
        for k in 0..3u64 {
            let e = applied(wire::estimate(k, 0, &x(1e-3), 0, 0, 2));
            reference.update(k, s.time_of(k), &x(1e-3));
            eta(c.step(&e, 0, None, None, &mut fake_clock()));
        }
        // Measurement 3 says the plant held command 1's torque over [t_2, t_3) (a miss): the
        // integral state does not take tick 3's error in.
        let mut e3 = wire::estimate(3, 0, &x(2e-3), 0, 0, 2);
        e3.applied_seq = 1;
        let frozen = reference
            .clone()
            .update_after(3, s.time_of(3), &x(2e-3), false);
        let integrated = reference.clone().update(3, s.time_of(3), &x(2e-3));
        let got = eta(c.step(&e3, 0, None, None, &mut fake_clock()));
        assert_eq!(got.map(f64::to_bits), frozen.eta.map(f64::to_bits));
        assert_ne!(got, integrated.eta);
        assert_eq!(c.frozen, 1);
        // A skipped tick's estimate is answered for the record only and changes nothing.
        let mut e4 = applied(wire::estimate(4, 0, &x(5e-3), 0, 0, 2));
        e4.header.kind = nmpc_msgs::TickKind::Skipped as u32;
        let Step::Record(rec) = c.step(&e4, 0, None, None, &mut fake_clock()) else {
            panic!("a skipped tick is recorded");
        };
        assert_eq!(rec.status(), CommandStatus::SkippedTick);
        assert!(rec.header.is_skipped());
        assert_eq!(c.stage.estimator.z, {
            let mut r = reference.clone();
            r.update_after(3, s.time_of(3), &x(2e-3), false);
            r.estimator.z
        });
    }

    #[test]
    fn a_warm_up_round_is_answered_and_changes_nothing() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = ControllerTask::new(&s, TickFaults::none(), false);
        let before = c.stage.clone();
        let mut w = wire::estimate(7, 0, &x(0.0), 0, 0, 2);
        w.header.kind = nmpc_msgs::TickKind::WarmUp as u32;
        let Step::WarmUp(out) = c.step(&w, 0, None, None, &mut fake_clock()) else {
            panic!("a warm-up round is answered");
        };
        assert!(out.header.is_warm_up() && out.header.seq == 7);
        assert_eq!(c.stage.estimator, before.estimator);
        // Tick 0 comes next as if nothing had happened.
        let e0 = applied(wire::estimate(0, 0, &x(0.0), 0, 0, 2));
        assert!(matches!(
            c.step(&e0, 0, None, None, &mut fake_clock()),
            Step::Publish { missed: 0, .. }
        ));
    }

    #[test]
    fn a_restarted_controller_resumes_from_the_applied_eta() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        // A controller that ran 2000 ticks has built up its integral state.
        let mut first = ControllerTask::new(&s, TickFaults::none(), false);
        let xs = |k: u64| x(1e-4 * ((k % 7) as f64));
        let mut last = None;
        for k in 0..2000u64 {
            let e = applied(wire::estimate(k, 0, &xs(k), 0, 0, 2));
            if let Step::Publish { output, .. } = first.step(&e, 0, None, None, &mut fake_clock()) {
                last = Some(output);
            }
        }
        let last = last.unwrap();
        let (u, eta) = wire::gate_input(&last, 2).unwrap();
        assert!(
            eta.abs().max() > 1e-3,
            "the integral state is not trivial: {eta}"
        );
        // The plant applied that command: measurement 2000 says so.
        let plant_applied = AppliedTick {
            u,
            eta,
            seq: 1999,
            ..AppliedTick::none()
        };
        let m = wire::measurement(
            2000,
            0,
            &nmpc_core::njoint::JointVector::zeros(),
            &plant_applied,
            2,
        );
        let mut restarted = ControllerTask::new(&s, TickFaults::none(), true);
        let mut fresh = ControllerTask::new(&s, TickFaults::none(), false);
        let e = applied(wire::estimate(2000, 0, &xs(2000), 0, 0, 2));
        let Step::Publish { output, .. } = restarted.step(&e, 0, None, Some(&m), &mut fake_clock())
        else {
            panic!()
        };
        assert_eq!(output.status(), CommandStatus::Resumed);
        assert_eq!(restarted.resumed_from, Some(Some(2000)));
        let Step::Publish { output: cold, .. } = fresh.step(&e, 0, None, None, &mut fake_clock())
        else {
            panic!()
        };
        // Resumed: eta^ continues from the applied one; a cold start would begin from 0.
        let resumed_eta = wire::gate_input(&output, 2).unwrap().1;
        let cold_eta = wire::gate_input(&cold, 2).unwrap().1;
        assert!(
            (resumed_eta - eta).abs().max() < 1e-2 * eta.abs().max(),
            "{resumed_eta} vs {eta}"
        );
        assert!(
            (cold_eta - eta).abs().max() > 0.5 * eta.abs().max(),
            "{cold_eta} vs {eta}"
        );
    }

    #[test]
    fn injects_its_own_corrupt_and_drop_faults() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let plan = nmpc_core::faults::FaultPlan::from_toml(
            "[[fault]]\nkind = \"corrupt\"\ntarget = \"controller\"\nstart_s = 0.0001\nticks = 1\n\
             [[fault]]\nkind = \"drop\"\ntarget = \"controller\"\nstart_s = 0.0002\nticks = 1\n",
            "t.toml",
            "t",
            s.h,
            1.0,
        )
        .unwrap();
        let mut c = ControllerTask::new(&s, plan.tick_faults(Role::Controller), false);
        let mut out = Vec::new();
        for k in 0..4u64 {
            let e = applied(wire::estimate(k, 0, &x(0.0), 0, 0, 2));
            out.push(match c.step(&e, 0, None, None, &mut fake_clock()) {
                Step::Publish { output, .. } => Some(output.u[0].is_nan()),
                Step::Withheld => None,
                other => panic!("{other:?}"),
            });
        }
        assert_eq!(out, [Some(false), Some(true), None, Some(false)]);
        assert_eq!((c.injected.dropped, c.injected.corrupted), (1, 1));
    }
}
