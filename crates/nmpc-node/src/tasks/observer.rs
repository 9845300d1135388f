//! The observer's task (docs/processes.md step 5): measurement `k` -> estimate `k` with
//! [`ObserverStage`] (the high-gain observer, eq. (31) of the paper), rejecting invalid
//! measurements and predicting over them and over gaps, and starting a restarted observer
//! from two measurements.

use nmpc_core::faults::TickFaults;
use nmpc_core::njoint::{JointVector, LoopArm, ObserverStage};
use nmpc_core::Scenario;
use nmpc_msgs::{Estimate, EstimateStatus, Measurement};

use super::{Clock, Step};
use crate::wire;
use crate::{Injected, InjectedCounts};
use nmpc_core::seqs::{Accept, SeqTracker};

/// Longest gap of missing measurements the observer predicts over; a longer one (a stopped
/// observer that lost its backlog, say) restarts it from the measurements instead: 0.1 s of
/// open-loop prediction is already far from the arm.
pub const MAX_PREDICTED_GAP: u64 = 1000;

/// The observer's per-tick work, a pure function of its state, the measurement and the clock.
pub struct ObserverTask {
    stage: ObserverStage<LoopArm>,
    /// The arm's joint count n.
    n: usize,
    seq: SeqTracker,
    /// The scenario's `safety.measurement_limit_rad`.
    limit_rad: f64,
    /// The last applied `u + eta^` seen (the prediction input when a measurement is lost).
    u_eta: JointVector,
    /// Restarting: the first valid measurement (seq, y) of a restarted observer, kept to
    /// seed the velocity from the second.
    restart: Restart,
    /// The observer's own delay, drop and corrupt faults.
    faults: TickFaults,
    /// Fault counters: delayed, dropped, corrupted ticks.
    pub injected: InjectedCounts,
    /// Measurements rejected (invalid) and predicted over.
    pub rejected: u64,
    /// Missing measurements predicted over.
    pub predicted_gap: u64,
}

/// A restarted observer's state.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Restart {
    /// Not restarting (a normal start, or done).
    No,
    /// Restarted, no valid measurement yet.
    Waiting,
    /// Restarted; this measurement seeds the velocity.
    Seeded(u64, JointVector),
}

impl ObserverTask {
    pub fn new(s: &Scenario, faults: TickFaults, restarted: bool) -> Self {
        Self {
            stage: s.observer_stage(),
            n: s.joints(),
            seq: SeqTracker::unbounded(),
            limit_rad: s.safety.measurement_limit_rad,
            u_eta: JointVector::zeros(),
            restart: if restarted {
                Restart::Waiting
            } else {
                Restart::No
            },
            faults,
            injected: InjectedCounts::default(),
            rejected: 0,
            predicted_gap: 0,
        }
    }

    /// Measurement `k` -> estimate `k`. `clock` reads CLOCK_MONOTONIC ns (a parameter so that
    /// tests can fake it).
    ///
    /// - Invalid measurement (not finite, beyond `measurement_limit_rad`, wrong joint count):
    ///   rejected; the estimate is the model's prediction (`status = Predicted`).
    /// - Missing measurements before `k` (a seq gap): predicted over, one tick each, then `k`
    ///   corrects as usual (`missed` says how many); a gap over [`MAX_PREDICTED_GAP`] restarts.
    /// - Restarted (`--restarted`): the first valid measurement seeds the velocity and is not
    ///   answered; the second initialises q^ = y_k, v^ = (y_k - y_{k-1}) / h
    ///   (`status = Restarted`).
    pub fn step(
        &mut self,
        m: &Measurement,
        received_ns: u64,
        clock: &mut impl Clock,
    ) -> Step<Estimate> {
        if m.header.is_warm_up() {
            return self.warm_up(m, received_ns);
        }
        if !m.header.is_run_tick() {
            return Step::Invalid;
        }
        let k = m.header.seq;
        let missed = match self.seq.accept(k) {
            Accept::New { missed } => missed,
            // A duplicate or an older sample (never beyond the range: the stream is unbounded).
            _ => return Step::Stale,
        };
        let start = clock.now_ns();
        let input = wire::observer_input_within(m, self.limit_rad, self.n);
        let (x, status) = match (self.restart, input) {
            (Restart::Waiting, Ok(i)) => {
                self.restart = Restart::Seeded(k, i.y);
                self.u_eta = i.u_eta;
                return Step::Withheld;
            }
            (Restart::Waiting, Err(_)) => return Step::Invalid,
            (Restart::Seeded(k0, y0), Ok(i)) => {
                let before = (k0 + 1 == k).then_some(&y0);
                self.stage.restart_from(&i.y, before);
                self.u_eta = i.u_eta;
                self.restart = Restart::No;
                (self.stage.x, EstimateStatus::Restarted)
            }
            (Restart::Seeded(..), Err(_)) => {
                self.restart = Restart::Waiting;
                return Step::Invalid;
            }
            (Restart::No, Ok(i)) if missed > MAX_PREDICTED_GAP => {
                self.stage.restart_from(&i.y, None);
                self.u_eta = i.u_eta;
                (self.stage.x, EstimateStatus::Restarted)
            }
            (Restart::No, Ok(i)) => {
                for _ in 0..missed {
                    self.stage.predict(&self.u_eta);
                }
                self.predicted_gap += missed;
                self.u_eta = i.u_eta;
                (self.stage.update(&i.y, &i.u_eta), EstimateStatus::Corrected)
            }
            (Restart::No, Err(_)) => {
                for _ in 0..missed.min(MAX_PREDICTED_GAP) {
                    self.stage.predict(&self.u_eta);
                }
                if let Some(u_eta) = wire::applied_u_eta(m, self.n) {
                    self.u_eta = u_eta;
                }
                self.rejected += 1;
                (self.stage.predict(&self.u_eta), EstimateStatus::Predicted)
            }
        };
        let mut output = wire::estimate_with(
            k,
            m.header.sample_time_ns,
            &x,
            (received_ns, 0),
            status,
            u32::try_from(missed).unwrap_or(u32::MAX),
            self.n,
        );
        let injected = crate::inject(
            &self.faults,
            k,
            &mut self.injected,
            |v| output.qhat[0] = v,
            clock,
        );
        if injected == Injected::Withhold {
            return Step::Withheld;
        }
        output.measurement_published_ns = m.header.publish_time_ns;
        output.applied_seq = m.applied_seq;
        // A skipped tick's estimate says so: the record has it, the controller does not answer.
        output.header.kind = m.header.kind;
        let compute_ns = clock.now_ns().saturating_sub(start);
        output.compute_ns = compute_ns;
        Step::Publish {
            output,
            compute_ns,
            missed,
        }
    }
}

impl ObserverTask {
    /// What the task did, for the process's summary line.
    pub fn summary(&self) -> String {
        format!(
            "measurements rejected and predicted over {}, missing ones predicted over {}; faults injected: {}",
            self.rejected, self.predicted_gap, self.injected
        )
    }

    /// A warm-up round: the update of a copy of the stage (the state does not change), answered
    /// with an estimate of the same round.
    fn warm_up(&self, m: &Measurement, received_ns: u64) -> Step<Estimate> {
        let mut copy = self.stage.clone();
        let x = match wire::observer_input(m, self.n) {
            Ok(i) => copy.update(&i.y, &i.u_eta),
            Err(_) => copy.x,
        };
        let mut output = wire::estimate(m.header.seq, 0, &x, received_ns, 0, self.n);
        output.header.kind = m.header.kind;
        output.measurement_published_ns = m.header.publish_time_ns;
        output.applied_seq = m.applied_seq;
        Step::WarmUp(output)
    }
}

impl super::FollowerTask for ObserverTask {
    type In = Measurement;
    type Out = Estimate;
    const ROLE: nmpc_core::Role = nmpc_core::Role::Observer;

    fn step(
        &mut self,
        input: &Measurement,
        received_ns: u64,
        _start: Option<&nmpc_msgs::Control>,
        _applied: Option<&Measurement>,
        clock: &mut impl Clock,
    ) -> Step<Estimate> {
        ObserverTask::step(self, input, received_ns, clock)
    }

    fn faults_mut(&mut self) -> &mut TickFaults {
        &mut self.faults
    }

    fn restart_note(&self) -> &'static str {
        "initialising from the next two measurements"
    }

    fn summary(&self) -> String {
        ObserverTask::summary(self)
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

    fn scenario() -> Scenario {
        Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap()
    }

    fn fake_clock() -> impl FnMut() -> u64 {
        let mut t = 1_000;
        move || {
            t += 250;
            t
        }
    }

    #[test]
    fn steps_like_the_stage_and_stamps_the_estimate() {
        let s = scenario();
        let mut obs = ObserverTask::new(&s, TickFaults::none(), false);
        let mut reference = s.observer_stage();
        let prev = AppliedTick {
            u: v2(2.7e7, -3.0),
            eta: v2(0.5, 0.25),
            seq: 0,
            ..AppliedTick::none()
        };
        for k in 0..3u64 {
            let y = v2(1e-3 * k as f64, -2e-3 * k as f64);
            let applied = if k == 0 { AppliedTick::none() } else { prev };
            let m = wire::measurement(k, k * 100_000, &y, &applied, 2);
            let Step::Publish {
                output,
                compute_ns,
                missed,
            } = obs.step(&m, 42, &mut fake_clock())
            else {
                panic!("tick {k} not handled");
            };
            let x = reference.update(&y, &(applied.u + applied.eta));
            let back = wire::observer_state(&output, 2).unwrap();
            assert_eq!(back, x);
            assert_eq!(back.q.map(f64::to_bits), x.q.map(f64::to_bits));
            assert_eq!(
                (output.header.seq, output.header.sample_time_ns),
                (k, k * 100_000)
            );
            assert_eq!(
                (output.measurement_received_ns, output.compute_ns),
                (42, 250)
            );
            assert_eq!((compute_ns, missed), (250, 0));
        }
    }

    fn publish(step: Step<Estimate>) -> (Estimate, u64) {
        match step {
            Step::Publish { output, missed, .. } => (output, missed),
            other => panic!("expected an estimate, got {other:?}"),
        }
    }

    #[test]
    fn rejects_invalid_measurements_and_predicts_over_them_and_over_gaps() {
        let s = scenario();
        let mut obs = ObserverTask::new(&s, TickFaults::none(), false);
        let mut reference = s.observer_stage();
        let zero = nmpc_core::njoint::JointVector::zeros();
        let m0 = wire::measurement(0, 0, &zero, &AppliedTick::none(), 2);
        let (e0, _) = publish(obs.step(&m0, 0, &mut fake_clock()));
        reference.update(&zero, &zero);
        assert_eq!(e0.status(), EstimateStatus::Corrected);
        assert_eq!(obs.step(&m0, 0, &mut fake_clock()), Step::Stale);
        for (bad, what) in [
            (f64::NAN, "nan"),
            (f64::INFINITY, "inf"),
            (1e6, "out of range"),
        ] {
            let k = obs.seq.next();
            let mut m = wire::measurement(k, 0, &zero, &AppliedTick::none(), 2);
            m.y[0] = bad;
            let (e, _) = publish(obs.step(&m, 0, &mut fake_clock()));
            assert_eq!(e.status(), EstimateStatus::Predicted, "{what}");
            assert_eq!(e.header.seq, k);
            let x = reference.predict(&zero);
            assert_eq!(wire::observer_state(&e, 2).unwrap(), x, "{what}");
        }
        // Seq 6 after 3: 4 and 5 are predicted over, then 6 corrects.
        let y = v2(1e-3, 0.0);
        let m6 = wire::measurement(6, 0, &y, &AppliedTick::none(), 2);
        let (e6, missed) = publish(obs.step(&m6, 0, &mut fake_clock()));
        assert_eq!(
            (missed, e6.missed, e6.status()),
            (2, 2, EstimateStatus::Corrected)
        );
        reference.predict(&zero);
        reference.predict(&zero);
        assert_eq!(
            wire::observer_state(&e6, 2).unwrap(),
            reference.update(&y, &zero)
        );
        assert!(wire::observer_state(&e6, 2)
            .unwrap()
            .q
            .iter()
            .all(|v| v.is_finite()));
    }

    #[test]
    fn a_restarted_observer_starts_from_two_measurements() {
        let s = scenario();
        let mut obs = ObserverTask::new(&s, TickFaults::none(), true);
        let y1 = v2(0.5, -0.25);
        let y2 = v2(0.5001, -0.2502);
        let m1 = wire::measurement(500, 0, &y1, &AppliedTick::none(), 2);
        assert_eq!(obs.step(&m1, 0, &mut fake_clock()), Step::Withheld);
        let m2 = wire::measurement(501, 0, &y2, &AppliedTick::none(), 2);
        let (e, _) = publish(obs.step(&m2, 0, &mut fake_clock()));
        assert_eq!(e.status(), EstimateStatus::Restarted);
        let x = wire::observer_state(&e, 2).unwrap();
        assert_eq!(x.q, y2);
        let v = (y2 - y1) / s.h;
        assert!((x.v - v).abs().max() < 1e-9, "{} vs {v}", x.v);
        // Then it runs as usual.
        let m3 = wire::measurement(502, 0, &y2, &AppliedTick::none(), 2);
        assert_eq!(
            publish(obs.step(&m3, 0, &mut fake_clock())).0.status(),
            EstimateStatus::Corrected
        );
    }

    #[test]
    fn injects_its_own_drop_and_corrupt_faults_by_tick() {
        let s = scenario();
        let plan = nmpc_core::faults::FaultPlan::from_toml(
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.0001\nticks = 2\n\
             [[fault]]\nkind = \"corrupt\"\ntarget = \"observer\"\nstart_s = 0.0003\nticks = 1\nvalue = \"inf\"\n",
            "t.toml",
            "t",
            s.h,
            1.0,
        )
        .unwrap();
        let mut obs = ObserverTask::new(&s, plan.tick_faults(Role::Observer), false);
        let zero = nmpc_core::njoint::JointVector::zeros();
        let mut got = Vec::new();
        for k in 0..5u64 {
            let m = wire::measurement(k, 0, &zero, &AppliedTick::none(), 2);
            got.push(match obs.step(&m, 0, &mut fake_clock()) {
                Step::Publish { output, .. } => Some(output.qhat[0]),
                Step::Withheld => None,
                other => panic!("{other:?}"),
            });
        }
        let shape: Vec<_> = got.iter().map(|v| v.map(|x| x.is_finite())).collect();
        assert_eq!(
            shape,
            [Some(true), None, None, Some(false), Some(true)],
            "{got:?}"
        );
        assert_eq!(got[3], Some(f64::INFINITY));
        assert_eq!((obs.injected.dropped, obs.injected.corrupted), (2, 1));
    }
}
