//! The paper's claims, and the closed loop's predicted behaviour, as tests on the built-in
//! scenarios (docs/design.md section 5, "what the model predicts").

use nmpc_core::model::ArmModel;
use nmpc_core::observer::ObserverState;
use nmpc_core::stages::{ControllerStage, PlantStage};
use nmpc_core::{simulate, Row, Scenario, Status, Vector, JOINTS};

fn run(name: &str) -> (Scenario, Vec<Row<JOINTS>>, nmpc_core::SimOutcome) {
    let s = Scenario::load(name).unwrap();
    let mut rows = Vec::with_capacity(s.ticks as usize);
    let out = simulate(&s, |r| rows.push(*r));
    (s, rows, out)
}

fn mean_abs_error(rows: &[Row<JOINTS>], from: f64, to: f64) -> Vector<JOINTS> {
    let sel: Vec<_> = rows.iter().filter(|r| r.t >= from && r.t <= to).collect();
    assert!(!sel.is_empty());
    sel.iter()
        .fold(Vector::zeros(), |acc, r| acc + r.tracking_error().abs())
        / sel.len() as f64
}

#[test]
fn every_builtin_scenario_loads() {
    for name in nmpc_core::scenario::builtin_names() {
        let s = Scenario::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s.h, 1e-4, "{name}: h must be exactly 1e-4");
        assert_eq!(s.ticks, 60_000, "{name}");
    }
}

/// With the true state fed back, no observer and no disturbance, (34) makes the tracking
/// error obey e'' + k2 e' + k1 e = 0. At h = 1 us (so that the zero-order hold is negligible
/// against the 0.8 ms time constant) the simulated error follows the analytic solution.
#[test]
fn true_state_feedback_error_decays_as_the_analytic_solution() {
    let mut s = Scenario::load("paper-nominal").unwrap();
    s.h = 1e-6;
    let mut plant = PlantStage::new(&s);
    plant.substeps = 1;
    let mut ctrl = ControllerStage::new(&s);
    // Constant reference qr = 0 (a sine of zero amplitude) and an initial error e0.
    ctrl.reference = nmpc_core::reference::Reference::Sine {
        amplitude: Vector::zeros(),
        omega: 1.0,
    };
    let e0 = Vector::<JOINTS>::new(0.01, -0.02);
    plant.arm.q = e0;
    let (k1, k2) = (s.controller.gains.k1, s.controller.gains.k2);
    // Underdamped: e(t) = e^{-a t} (e0 cos(w t) + (a e0 / w) sin(w t)), a = k2/2.
    let a = k2 / 2.0;
    let w = (k1 - a * a).sqrt();
    let mut worst: f64 = 0.0;
    let steps = 5_000; // 5 ms, about six time constants
    for k in 0..steps {
        let t = k as f64 * s.h;
        let analytic = e0 * ((-a * t).exp() * ((w * t).cos() + a / w * (w * t).sin()));
        worst = worst.max((plant.arm.q - analytic).abs().max());
        let x = ObserverState {
            q: plant.arm.q,
            v: plant.arm.dq,
        };
        let cmd = ctrl.update(k, t, &x);
        plant.advance(t, &cmd.torque.u);
    }
    let scale = e0.abs().max();
    assert!(
        worst < 1e-3 * scale,
        "worst deviation {worst} rad of {scale}"
    );
    // And the error is gone: e^{-1250 * 5e-3} = 0.2 %.
    assert!(
        plant.arm.q.abs().max() < 5e-3 * scale,
        "e(5 ms) = {}",
        plant.arm.q
    );
}

/// Without compensation, a constant disturbance leaves the steady error
/// e = (1/kb) (1 + (k2 ka + kb) / k1) D0(q)^-1 b = 3.85e-7 D0^-1 b (the observer's bias
/// carried through the control law). Checked on the step reference once the arm has
/// settled, where it is exact.
#[test]
fn uncompensated_disturbance_leaves_the_predicted_steady_error() {
    let (s, rows, out) = run("step-disturbance-none");
    assert_eq!(out.diverged_at, None);
    let (k1, k2) = (s.controller.gains.k1, s.controller.gains.k2);
    let (ka, kb) = (s.observer.ka, s.observer.kb);
    let factor = (1.0 + (k2 * ka + kb) / k1) / kb;
    assert!((factor - 3.85e-7).abs() < 1e-9, "factor {factor}");
    let b = s.disturbance.at(3.0);
    let q_final = Vector::<JOINTS>::new(1.0, 0.8);
    let d0 = s.model.inertia(&q_final);
    let predicted = d0.try_inverse().unwrap() * b * factor;
    let at = |t: f64| rows[(t / s.h).round() as usize];
    for t in [2.5, 3.0, 3.9] {
        let e = at(t).tracking_error();
        for i in 0..JOINTS {
            let rel = (e[i] - predicted[i]).abs() / predicted[i].abs();
            assert!(
                rel < 1e-3,
                "t = {t}: e{} = {:e}, predicted {:e}",
                i + 1,
                e[i],
                predicted[i]
            );
        }
    }
    // Before the disturbance and after it ends the arm sits on the reference.
    assert!(at(5.5).tracking_error().abs().max() < 1e-8);
}

/// The integral estimator (36) removes the steady error: mean |e| over [2 s, 4 s] is at
/// least 100 times smaller than without compensation.
#[test]
fn integral_estimator_removes_the_steady_error() {
    let (_, none, _) = run("paper-disturbance-none");
    let (_, integral, out) = run("paper-disturbance-integral");
    assert_eq!(out.diverged_at, None);
    let e_none = mean_abs_error(&none, 2.0, 4.0);
    let e_int = mean_abs_error(&integral, 2.0, 4.0);
    for i in 0..JOINTS {
        assert!(
            e_none[i] > 1e-7,
            "the disturbance does leave an error: {e_none}"
        );
        assert!(
            e_int[i] * 100.0 < e_none[i],
            "joint {}: integral {:e} vs none {:e}",
            i + 1,
            e_int[i],
            e_none[i]
        );
    }
    // And it has learnt the disturbance: eta^ = b = 10 N m in [2 s, 4 s).
    let eta = integral[30_000].eta;
    assert!(
        (eta - Vector::repeat(10.0)).abs().max() < 0.05,
        "eta^ = {eta}"
    );
}

/// The observer converges: from 0.1 rad of initial error to below 2e-5 rad within 50 ms and
/// below a micro-radian after 1 s, in every built-in scenario that does not diverge.
#[test]
fn observer_converges() {
    for name in nmpc_core::scenario::builtin_names() {
        let (_, rows, out) = run(name);
        if out.diverged_at.is_some() {
            continue;
        }
        let e0 = rows[0].observer_angle_error().abs().max();
        assert!(
            (e0 - 0.1).abs() < 1e-12,
            "{name}: initial observer error {e0}"
        );
        let late = rows[500..]
            .iter()
            .map(|r| r.observer_angle_error().abs().max())
            .fold(0.0, f64::max);
        assert!(
            late < 2e-5,
            "{name}: observer angle error after 50 ms {late}"
        );
        let settled = rows[(1.0 / 1e-4) as usize..]
            .iter()
            .map(|r| r.observer_angle_error().abs().max())
            .fold(0.0, f64::max);
        assert!(
            settled < 1e-6,
            "{name}: observer angle error after 1 s {settled}"
        );
    }
}

/// The paper's literal P = 1e6 I in the Lyapunov estimator diverges: the simulation
/// stops at the first diverged row and the assessment says so with its time. The time is
/// pinned (0.094 s, docs/reproduction.md, "Why the Lyapunov scenarios diverge": a real closed-loop pole of
/// +31 to +73 /s growing from the start-up transient), so that another bug that also
/// diverges, sooner or later, does not pass for this one.
#[test]
fn literal_lyapunov_p_diverges_and_is_reported() {
    for name in ["paper-disturbance-lyapunov", "paper-mismatch-lyapunov"] {
        let (s, rows, out) = run(name);
        let k = out
            .diverged_at
            .unwrap_or_else(|| panic!("{name} did not diverge"));
        assert_eq!(rows.len() as u64, k + 1);
        assert!(rows.last().unwrap().diverged(s.bounds.divergence_limit));
        assert!(rows[..k as usize]
            .iter()
            .all(|r| !r.diverged(s.bounds.divergence_limit)));
        let t = s.time_of(k);
        assert!(
            (t - 0.094).abs() <= 1e-3,
            "{name} diverged at {t} s, not 0.094 s"
        );
        let mut a = nmpc_core::Assessor::new(s.bounds);
        rows.iter().for_each(|r| a.push(r));
        let a = a.finish();
        assert_eq!(a.status, Status::Diverged);
        assert_eq!(a.diverged_at_s, Some(t));
    }
}

/// Mean |e| over [2 s, 4 s] of a run that must not diverge.
fn steady_error(name: &str) -> Vector<JOINTS> {
    steady_error_of(&Scenario::load(name).unwrap())
}

fn steady_error_of(s: &Scenario) -> Vector<JOINTS> {
    let mut rows = Vec::with_capacity(s.ticks as usize);
    let out = simulate(s, |r| rows.push(*r));
    assert_eq!(out.diverged_at, None, "{} diverged", s.file.name);
    mean_abs_error(&rows, 2.0, 4.0)
}

/// The built-in scenario `name` with each `from` replaced by its `to` in its file.
fn variant(name: &str, edits: &[(&str, &str)]) -> Scenario {
    let mut text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == name)
        .unwrap()
        .1
        .to_string();
    for (from, to) in edits {
        assert!(text.contains(from), "{name} has no `{from}`");
        text = text.replace(from, to);
    }
    Scenario::from_toml(&text, &format!("{name} with {edits:?}")).unwrap()
}

/// The edit that negates the disturbance b = 10 N m.
const B_NEGATED: (&str, &str) = ("torque_n_m = [10.0, 10.0]", "torque_n_m = [-10.0, -10.0]");
/// The edit that starts the observer on the arm (no start-up error).
const OBSERVER_EXACT: (&str, &str) = ("initial_q_rad = [0.1, 0.1]", "initial_q_rad = [0.0, 0.0]");
/// The edit from Q = diag(1e12 I, I) to Q = diag(1e13 I, I).
const Q_1E13: (&str, &str) = (
    "q_position_diag = [1e12, 1e12]",
    "q_position_diag = [1e13, 1e13]",
);

/// The uncompensated error divided by the compensated one, per joint, with `edits` made to
/// both scenarios.
fn ratio_to_none(none: &str, with: &str, edits: &[(&str, &str)]) -> Vector<JOINTS> {
    steady_error_of(&variant(none, edits)).component_div(&steady_error_of(&variant(with, edits)))
}

/// Reading 1 of (35) (issue 11): P solved from (18) with the position-weighted
/// Q = diag(1e12 I, I) is stable and reduces the steady error of `paper-disturbance-none`
/// by at least 10x on joint 1 and 2x on joint 2 (an independent simulation gave about 24x
/// and 4x), and Q = diag(1e13 I, I) by at least 2x and 5x (it gave about 3x and 11x). The
/// error is reduced, not removed (fig. 5): it stays above 1 % of the uncompensated one,
/// where (36) takes it below 1 %. Ten times the weight makes the slow loop ten times faster
/// (see the next test): that one learns b, so it also reduces the error of the negated
/// disturbance, by at least 2x per joint.
#[test]
fn lyapunov_p_from_18_with_position_weighted_q_reduces_the_steady_error() {
    let none = steady_error("paper-disturbance-none");
    let q18 = steady_error("paper-disturbance-lyapunov-q18");
    let r = none.component_div(&q18);
    assert!(
        r[0] >= 10.0 && r[1] >= 2.0,
        "Q = diag(1e12 I, I): ratio {r}"
    );
    assert!(
        q18.iter().zip(&none).all(|(e, n)| *e > 0.01 * n),
        "{q18} vs {none}"
    );
    let q13 = steady_error_of(&variant("paper-disturbance-lyapunov-q18", &[Q_1E13]));
    let r = none.component_div(&q13);
    assert!(r[0] >= 2.0 && r[1] >= 5.0, "Q = diag(1e13 I, I): ratio {r}");
    let none = steady_error_of(&variant("paper-disturbance-none", &[B_NEGATED]));
    let q13 = steady_error_of(&variant(
        "paper-disturbance-lyapunov-q18",
        &[Q_1E13, B_NEGATED],
    ));
    let r = none.component_div(&q13);
    assert!(r.min() >= 2.0, "Q = diag(1e13 I, I), b negated: ratio {r}");
}

/// But at Q = diag(1e12 I, I) that reduction is not the estimator learning b. With b - eta^
/// held, the steady estimated errors are e^_q = (3.85e-7 - 1/kb) D0^-1 (b - eta^) and
/// e^_v = -(ka/kb) D0^-1 (b - eta^), so (35) is the slow loop
/// eta^' = (P21 3.75e-7 - P22 1e-4) D0^-2 (b - eta^) = 0.050 D0^-2 (b - eta^): a time
/// constant d^2 / 0.050 for an eigenvalue d of D0, 4 to 11 s along D0's soft direction as
/// q2 swings and over an hour along its stiff one. In [0.5 s, 4 s] it learns little of b;
/// what sets eta^ is the start-up transient (0.1 rad of observer error integrated through
/// P21). So eta^ is already more than 1 N m off zero at 0.45 s, before b is on; with b
/// negated (-10 N m) the same estimator reduces the error by less than 1.2x on each joint;
/// and with the observer starting on the arm (no start-up kick) by less than 2x (a time
/// constant of 4.4 s at best leaves at least 57 % of b's error in [2 s, 4 s]: at most 1.8x).
#[test]
fn lyapunov_p_from_18_reduction_comes_from_the_start_up_transient() {
    let (_, rows, _) = run("paper-disturbance-lyapunov-q18");
    let before_b = rows[4_500].eta;
    assert!(
        before_b.abs().max() > 1.0,
        "eta^(0.45 s) = {before_b}, b = 0"
    );
    for (edit, most) in [(B_NEGATED, 1.2), (OBSERVER_EXACT, 2.0)] {
        let r = ratio_to_none(
            "paper-disturbance-none",
            "paper-disturbance-lyapunov-q18",
            &[edit],
        );
        assert!(r.max() < most, "{edit:?}: ratio {r}");
    }
}

/// Reading 2 of (35) (issue 11): the paper's printed 2x2 P = 1e6 I acting on the position
/// error (B^T P e^ = 1e6 e_q) is stable and reduces the steady error, less than reading 1
/// (an independent simulation gave about 1.1x and 1.9x): at least 1.05x on joint 1 and 1.5x
/// on joint 2, and not removed (above half of the uncompensated error on joint 1). Unlike
/// the (18) reading at Q = diag(1e12 I, I) it still reduces the error with b negated (at
/// least 1.1x per joint): its slow loop (0.375 D0^-2) is 7.5 times faster and learns b.
#[test]
fn lyapunov_paper_2x2_p_on_the_position_error_reduces_the_steady_error() {
    let none = steady_error("paper-disturbance-none");
    let p2 = steady_error("paper-disturbance-lyapunov-p2x2");
    let r = none.component_div(&p2);
    assert!(r[0] >= 1.05 && r[1] >= 1.5, "ratio {r}");
    assert!(p2[0] > 0.5 * none[0], "{p2} vs {none}");
    let r = ratio_to_none(
        "paper-disturbance-none",
        "paper-disturbance-lyapunov-p2x2",
        &[B_NEGATED],
    );
    assert!(r.min() >= 1.1, "b = -10 N m: ratio {r}");
}

/// Under the mismatch plant (payload, friction, b), both readings still reduce the steady
/// error of the same plant without an estimator (`paper-mismatch-none`): by at least 1.2x
/// on each joint.
#[test]
fn both_lyapunov_readings_reduce_the_error_under_mismatch() {
    let none = steady_error("paper-mismatch-none");
    for name in [
        "paper-mismatch-lyapunov-q18",
        "paper-mismatch-lyapunov-p2x2",
    ] {
        let r = none.component_div(&steady_error(name));
        assert!(r.min() >= 1.2, "{name}: ratio {r}");
    }
}

/// The first torques (docs/design.md's "about 2.7e7 N m" is the peak, not the first one): at
/// t = 0 the observer is 0.1 rad off, so u_0 = D0(q^) (-k1 0.1 + k2 qr'(0)) + G0(q^), about
/// -6.3e6 N m on joint 1 (-1.9e6 on joint 2). The observer's first step pulls q^ to about
/// 0.01 rad and v^ to about -570 rad/s, so u_1 is about D0 k2 570, 2.7e7 N m on joint 1
/// (8.2e6 on joint 2): the largest torque of the run.
#[test]
fn the_first_torques_are_u0_minus_6_3e6_and_the_peak_u1_2_7e7() {
    let (s, rows, _) = run("paper-disturbance-none");
    let (u0, u1) = (rows[0].u, rows[1].u);
    let near = |x: f64, want: f64| (x - want).abs() <= 0.02 * want.abs();
    assert!(near(u0[0], -6.3e6), "u_0 = {u0}");
    assert!(near(u1[0], 2.7e7), "u_1 = {u1}");
    let q = Vector::<JOINTS>::repeat(0.1);
    let (k1, k2) = (s.controller.gains.k1, s.controller.gains.k2);
    let dy = s.model.dynamics(&q, &Vector::zeros());
    let dqr0 = Vector::<JOINTS>::new(1.0, 0.8);
    let closed_form = dy.d * (Vector::repeat(-k1 * 0.1) + dqr0 * k2) + dy.g;
    assert!(
        (u0 - closed_form).abs().max() < 1e-6,
        "{u0} vs {closed_form}"
    );
    let peak = rows.iter().map(|r| r.u.abs().max()).fold(0.0, f64::max);
    assert_eq!(peak, u1.abs().max(), "u_1 is the peak");
}

#[test]
fn simulation_is_deterministic() {
    let (_, a, _) = run("paper-mismatch-integral");
    let (_, b, _) = run("paper-mismatch-integral");
    assert!(a == b);
}

#[test]
fn torque_limit_clips_and_the_integrator_does_not_wind_up() {
    // A 300 N m limit clips the start-up transient. With conditional integration the loop
    // settles; the report of what it does is the test's subject, so check it converges.
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == "paper-disturbance-integral")
        .unwrap()
        .1
        .replace(
            "horizon_s = 1e-3",
            "horizon_s = 1e-3\ntorque_limit_n_m = [300.0, 300.0]",
        );
    let s = Scenario::from_toml(&text, "limited").unwrap();
    let mut rows = Vec::new();
    let out = simulate(&s, |r| rows.push(*r));
    assert_eq!(out.diverged_at, None);
    assert!(rows.iter().all(|r| r.u.abs().max() <= 300.0));
    assert!(
        rows[..100].iter().any(|r| r.u.abs().max() == 300.0),
        "the limit was hit"
    );
    let late = mean_abs_error(&rows, 3.0, 4.0);
    assert!(late.max() < 1e-6, "settled error {late}");
}
