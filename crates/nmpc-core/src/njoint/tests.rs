//! The n-joint laws against the const-generic two-link code (equal bit for bit at n = 2 on
//! the paper's arm), on the paper's arm as a tree (equal to 1e-12), and with per-joint gains
//! on a branched tree of 6 joints.

use nalgebra::DMatrix;

use super::pad;
use super::*;
use crate::controller::NmpcGains;
use crate::estimator::{Estimator as FixedEstimator, EstimatorLaw as FixedLaw};
use crate::lyapunov::solve_lyapunov;
use crate::model::TwoLinkArm;
use crate::observer::ObserverState;
use crate::plant::ArmPlant;
use crate::rbd::tests::{branched, two_link_spec, Rng};
use crate::rbd::{self, Data, Model};
use crate::reference::RefPoint as FixedRef;
use crate::scenario::{builtin_names, Scenario};
use crate::stages::PlantStage;
use crate::{Matrix, Vector};

const H: f64 = 1e-4;

fn integral_law() -> FixedLaw<2> {
    FixedLaw::Integral {
        l: Matrix::<2>::identity() * 100.0,
        gains: NmpcGains::from_horizon(1e-3),
    }
}

fn head2(v: &JointVector) -> Vector<2> {
    v.fixed_rows::<2>(0).into_owned()
}

/// Ticks of the side-by-side runs: 0.7 s, past the paper's disturbance step at 0.5 s.
const TICKS: u64 = 7000;

/// A scenario's loop (docs/design.md section 5) run by both codes side by side on one plant
/// (the scenario's, driven by the const-generic code's torque plus the scenario's
/// disturbance): every estimate, eta^, z, torque and clip flag equal, tick after tick, until
/// the end or until the run diverges (|value| > 1e8, as the assessor says).
fn closed_loop_is_identical(s: &Scenario) {
    let name = &s.file.name;
    let model = s.model;
    let old_law = s.controller;
    let new_law = Nmpc {
        gains: Gains::uniform(2, s.controller.gains),
        torque_limit: s.controller.torque_limit.as_ref().map(pad),
    };
    let old_obs = s.observer;
    let new_obs = Observer::uniform(2, s.observer.ka, s.observer.kb);
    let mut old_est = FixedEstimator::new(s.estimator);
    let mut new_est = Estimator::new(2, EstimatorLaw::from_fixed(&s.estimator).unwrap());
    let mut arm = ClosedForm::<_, 2>(model);
    let mut plant = ArmPlant {
        model: s.plant_model,
        friction: s.friction,
        q: s.q0,
        dq: s.dq0,
    };
    let mut old_x = ObserverState {
        q: s.observer_q0,
        v: s.observer_v0,
    };
    let mut new_x = State {
        q: pad(&s.observer_q0),
        v: pad(&s.observer_v0),
    };
    let (mut y_prev, mut ue_prev) = (Vector::<2>::zeros(), Vector::<2>::zeros());
    let mut clipped = [false; 2];
    for k in 0..TICKS.min(s.ticks) {
        let t = k as f64 * s.h;
        let y = plant.q;
        if k >= 1 {
            old_x = old_obs.step(&model, &old_x, &y_prev, &y, &ue_prev, s.h);
            new_x = new_obs.step(
                &mut arm,
                &new_x,
                &pad(&y_prev),
                &pad(&y),
                &pad(&ue_prev),
                s.h,
            );
        }
        assert!(
            head2(&new_x.q) == old_x.q && head2(&new_x.v) == old_x.v,
            "{name}: x^ differs at tick {k}"
        );
        let r: FixedRef<2> = s.reference.at(t);
        let eta = old_est.update(&model, k, s.h, &old_x, &r, &clipped);
        let mut frozen = [false; MAX_JOINTS];
        frozen[..2].copy_from_slice(&clipped);
        let new_eta = new_est.update(&mut arm, k, s.h, &new_x, &(&r).into(), &frozen);
        assert!(head2(&new_eta) == eta, "{name}: eta^ differs at tick {k}");
        assert!(
            head2(&new_est.z) == old_est.z,
            "{name}: z differs at tick {k}"
        );
        let u = old_law.torque(&model, &old_x.q, &old_x.v, &r, &eta);
        let new_u = new_law.torque(&mut arm, &new_x.q, &new_x.v, &(&r).into(), &new_eta);
        assert!(head2(&new_u.u) == u.u, "{name}: u differs at tick {k}");
        assert_eq!(new_u.clipped[..2], u.clipped, "{name}: clip at tick {k}");
        assert!(new_u.u.rows(2, MAX_JOINTS - 2).iter().all(|&v| v == 0.0));
        clipped = u.clipped;
        plant.advance(&(u.u + s.disturbance.at(t)), s.h, s.substeps);
        let values = [plant.q, plant.dq, u.u, eta];
        if values
            .iter()
            .flat_map(|v| v.iter())
            .any(|v| !v.is_finite() || v.abs() > 1e8)
        {
            eprintln!("{name}: diverged at tick {k}, equal until then");
            return;
        }
        (y_prev, ue_prev) = (y, u.u + eta);
    }
}

#[test]
fn every_builtin_scenario_runs_the_same_bits_as_the_const_generic_code() {
    for name in builtin_names() {
        let mut s = Scenario::load(name).unwrap();
        closed_loop_is_identical(&s);
        // With a torque limit: clipping, and the integral law's conditional integration.
        s.controller.torque_limit = Some(Vector::<2>::new(300.0, 100.0));
        s.file.name = format!("{name} (limited)");
        closed_loop_is_identical(&s);
    }
}

#[test]
fn resume_gives_back_the_const_generic_integral_state() {
    let law = integral_law();
    let mut old = FixedEstimator::new(law);
    let mut new = Estimator::new(2, EstimatorLaw::from_fixed(&law).unwrap());
    let mut rng = Rng::new(7);
    for _ in 0..100 {
        let eta = Vector::<2>::new(rng.uniform(-1e4, 1e4), rng.uniform(-1e4, 1e4));
        let e_q = Vector::<2>::new(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1));
        let e_v = Vector::<2>::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
        old.resume_from(&eta, &e_q, &e_v);
        new.resume_from(&pad(&eta), &pad(&e_q), &pad(&e_v));
        assert!(head2(&new.z) == old.z && head2(&new.eta) == old.eta);
    }
    let skew = FixedLaw::Integral {
        l: Matrix::<2>::new(1.0, 0.5, 0.0, 1.0),
        gains: NmpcGains::from_horizon(1e-3),
    };
    assert!(EstimatorLaw::from_fixed(&skew).is_none());
}

fn rel(a: &JointVector, b: &JointVector) -> f64 {
    (a - b).amax() / b.amax().max(1.0)
}

/// The paper's arm as a tree and as its closed form give one law, observer and estimator
/// to 1e-12 (relative to the largest entry) at random states.
#[test]
fn the_paper_arm_as_a_tree_gives_the_closed_forms_laws() {
    let mut closed = ClosedForm::<_, 2>(TwoLinkArm::paper_nominal());
    let mut tree = TreeDynamics::new(Model::build(&two_link_spec(), &[]).unwrap());
    tree.expect_joints(2).unwrap();
    assert!(tree.expect_joints(3).is_err());
    let gains = NmpcGains::from_horizon(1e-3);
    let law = Nmpc {
        gains: Gains::uniform(2, gains),
        torque_limit: None,
    };
    let obs = Observer::uniform(2, 1e4, 1e8);
    let p = solve_lyapunov(&gains.a1(2), &DMatrix::identity(4, 4)).unwrap();
    let lyap = EstimatorLaw::lyapunov(2, &p, &DMatrix::identity(2, 2));
    let mut rng = Rng::new(3);
    let mut v2 = |r: f64| pad(&Vector::<2>::new(rng.uniform(-r, r), rng.uniform(-r, r)));
    for k in 1..500u64 {
        let x = State {
            q: v2(3.0),
            v: v2(2.0),
        };
        let r = RefPoint {
            q: x.q + v2(0.1),
            dq: x.v + v2(0.5),
            ddq: v2(5.0),
        };
        let (eta, y, y0) = (v2(50.0), x.q + v2(1e-3), x.q + v2(1e-3));
        let a = law.torque(&mut closed, &x.q, &x.v, &r, &eta).u;
        let b = law.torque(&mut tree, &x.q, &x.v, &r, &eta).u;
        assert!(rel(&b, &a) < 1e-12, "torque at {k}: {b} vs {a}");
        let a = obs.step(&mut closed, &x, &y0, &y, &eta, H);
        let b = obs.step(&mut tree, &x, &y0, &y, &eta, H);
        assert!(
            rel(&b.q, &a.q) < 1e-12 && rel(&b.v, &a.v) < 1e-12,
            "observer at {k}"
        );
        let mut ea = Estimator::new(2, lyap);
        let mut eb = Estimator::new(2, lyap);
        let a = ea.update(&mut closed, k, H, &x, &r, &[false; MAX_JOINTS]);
        let b = eb.update(&mut tree, k, H, &x, &r, &[false; MAX_JOINTS]);
        assert!(rel(&b, &a) < 1e-12, "lyapunov at {k}: {b} vs {a}");
    }
}

/// A random vector of `n` entries in +-r (the rest 0).
fn rand_vec(rng: &mut Rng, n: usize, r: f64) -> JointVector {
    JointVector::from_fn(|i, _| if i < n { rng.uniform(-r, r) } else { 0.0 })
}

/// On a branched tree of 6 joints with a horizon per joint, the law is (34) written out
/// with RNEA, the Lyapunov estimator is (35) written out with a dense solve, and the
/// integral estimator freezes exactly the clipped joints.
#[test]
fn per_joint_gains_on_a_six_joint_tree_are_the_papers_formulas() {
    let model = branched();
    let n = model.nv();
    assert_eq!(n, 6);
    let mut data = Data::new(&model);
    let mut arm = TreeDynamics::new(model.clone());
    let horizons = [1e-3, 2e-3, 1.5e-3, 5e-3, 1e-2, 3e-3];
    let gains = Gains::from_horizons(&horizons);
    assert_eq!(gains.k2[3], 5.0 / (2.0 * 5e-3));
    assert_eq!(gains.k1.as_slice()[6..], [0.0; 6]);
    let limit = JointVector::from_fn(|i, _| if i < n { 40.0 } else { 0.0 });
    let law = Nmpc {
        gains,
        torque_limit: Some(limit),
    };
    let a1 = gains.a1(n);
    let p = solve_lyapunov(&a1, &DMatrix::identity(2 * n, 2 * n)).unwrap();
    let resid = a1.transpose() * &p + &p * &a1 + DMatrix::identity(2 * n, 2 * n);
    assert!(
        resid.amax() < 1e-6 * p.amax(),
        "(18) residual {}",
        resid.amax()
    );
    let gamma_inv = DMatrix::<f64>::from_fn(n, n, |i, j| if i == j { 1.0 + i as f64 } else { 0.1 });
    let mut lyap = Estimator::new(n, EstimatorLaw::lyapunov(n, &p, &gamma_inv));
    let mut rng = Rng::new(11);
    for k in 1..200u64 {
        let x = State {
            q: rand_vec(&mut rng, n, 1.5),
            v: rand_vec(&mut rng, n, 1.0),
        };
        let r = RefPoint {
            q: x.q + rand_vec(&mut rng, n, 0.01),
            dq: x.v + rand_vec(&mut rng, n, 0.1),
            ddq: rand_vec(&mut rng, n, 2.0),
        };
        let eta = rand_vec(&mut rng, n, 5.0);
        let t = law.torque(&mut arm, &x.q, &x.v, &r, &eta);
        let (e_q, e_v) = (x.q - r.q, x.v - r.dq);
        let acc: Vec<f64> = (0..n)
            .map(|i| r.ddq[i] - gains.k1[i] * e_q[i] - gains.k2[i] * e_v[i])
            .collect();
        let id = rbd::rnea(
            &model,
            &mut data,
            &x.q.as_slice()[..n],
            &x.v.as_slice()[..n],
            &acc,
        );
        for i in 0..n {
            let u = (id[i] - eta[i]).clamp(-40.0, 40.0);
            assert!(
                (t.u[i] - u).abs() <= 1e-12 * u.abs().max(1.0),
                "u_{i} at {k}"
            );
            assert_eq!(t.clipped[i], (id[i] - eta[i]).abs() > 40.0);
        }
        // (35), one step from 0: eta = h Gamma^-1 D0^-1 (P21 e_q + P22 e_v).
        lyap.eta = JointVector::zeros();
        let got = lyap.update(&mut arm, k, H, &x, &r, &[false; MAX_JOINTS]);
        rbd::crba(&model, &mut data, &x.q.as_slice()[..n]);
        let m = DMatrix::from_fn(n, n, |i, j| data.m[(i, j)]);
        let e = DMatrix::from_fn(2 * n, 1, |i, _| if i < n { e_q[i] } else { e_v[i - n] });
        let bpe = (&p * e).rows(n, n).into_owned();
        let want = &gamma_inv * m.cholesky().unwrap().solve(&bpe) * H;
        for i in 0..n {
            assert!(
                (got[i] - want[i]).abs() <= 1e-12 * want.amax(),
                "eta_{i} at {k}"
            );
        }
    }
    let mut integral = Estimator::new(
        n,
        EstimatorLaw::Integral {
            l: JointVector::from_fn(|i, _| if i < n { 10.0 * (i + 1) as f64 } else { 0.0 }),
            gains,
        },
    );
    let x = State {
        q: rand_vec(&mut rng, n, 0.1),
        v: JointVector::zeros(),
    };
    let r = RefPoint {
        q: JointVector::zeros(),
        dq: JointVector::zeros(),
        ddq: JointVector::zeros(),
    };
    let mut frozen = [false; MAX_JOINTS];
    frozen[1] = true;
    frozen[4] = true;
    integral.update(&mut arm, 1, H, &x, &r, &frozen);
    for (i, &f) in frozen.iter().enumerate().take(n) {
        let z = if f { 0.0 } else { H * x.q[i] };
        assert_eq!(integral.z[i], z, "z_{i}");
        let eta = (x.q[i] * gains.k2[i] + z * gains.k1[i]) * 10.0 * (i + 1) as f64;
        assert!((integral.eta[i] - eta).abs() <= 1e-12 * eta.abs().max(1.0));
    }
}

/// The observer with per-joint gains finds a 6-joint tree held still from a wrong start.
#[test]
fn the_observer_finds_a_still_six_joint_tree() {
    let model = branched();
    let n = model.nv();
    let mut data = Data::new(&model);
    let mut arm = TreeDynamics::new(model.clone());
    let y = JointVector::from_fn(|i, _| if i < n { 0.1 * i as f64 - 0.2 } else { 0.0 });
    let u = rbd::gravity(&model, &mut data, &y.as_slice()[..n]).to_vec();
    let mut u_eta = JointVector::zeros();
    u_eta.as_mut_slice()[..n].copy_from_slice(&u);
    let eps: Vec<f64> = (0..n).map(|i| 1e-4 * (1.0 + 0.2 * i as f64)).collect();
    let obs = Observer {
        ka: JointVector::from_fn(|i, _| if i < n { 1.0 / eps[i] } else { 0.0 }),
        kb: JointVector::from_fn(|i, _| if i < n { 1.0 / (eps[i] * eps[i]) } else { 0.0 }),
    };
    let mut x = State {
        q: y + JointVector::from_fn(|i, _| if i < n { 0.1 } else { 0.0 }),
        v: JointVector::zeros(),
    };
    for _ in 0..200 {
        x = obs.step(&mut arm, &x, &y, &y, &u_eta, H);
    }
    assert!((x.q - y).amax() < 1e-9, "q^ = {}", x.q);
    assert!(x.v.amax() < 1e-5, "v^ = {}", x.v);
}

/// Both codes' observer and controller stages on the same plant stage, through what the
/// processes do besides the plain tick: a missing measurement (predict), a restarted
/// observer, a command the plant did not apply, a restarted controller resumed from the
/// plant's last u and eta^. Returns whether it ran to the end without diverging.
fn stages_are_identical(s: &Scenario) -> bool {
    use crate::stages::{ControllerStage as OldController, ObserverStage as OldObserver};
    let name = &s.file.name;
    let mut plant = PlantStage::new(s);
    let (mut old_obs, mut old_ctl) = (OldObserver::new(s), OldController::new(s));
    let mut obs = ObserverStage::from_scenario(s);
    let mut ctl = ControllerStage::from_scenario(s).unwrap();
    let (mut ue, mut u, mut eta) = (Vector::<2>::zeros(), Vector::zeros(), Vector::zeros());
    let mut y_before = plant.measure();
    for k in 0..TICKS.min(s.ticks) {
        let t = k as f64 * s.h;
        let y = plant.measure();
        let (xo, xn) = match k {
            1000 => (old_obs.predict(&ue), obs.predict(&pad(&ue))),
            2000 => {
                old_obs.restart_from(&y, Some(&y_before));
                obs.restart_from(&pad(&y), Some(&pad(&y_before)));
                (old_obs.x, obs.x)
            }
            _ => (old_obs.update(&y, &ue), obs.update(&pad(&y), &pad(&ue))),
        };
        assert!(
            head2(&xn.q) == xo.q && head2(&xn.v) == xo.v,
            "{name}: x^ at {k}"
        );
        if k == 4000 {
            old_ctl = OldController::new(s);
            old_ctl.resume(t, &xo, &u, &eta);
            ctl = ControllerStage::from_scenario(s).unwrap();
            ctl.resume(t, &xn, &pad(&u), &pad(&eta));
        }
        let applied = k != 3000;
        let co = old_ctl.update_after(k, t, &xo, applied);
        let cn = ctl.update_after(k, t, &xn, applied);
        assert!(head2(&cn.torque.u) == co.torque.u, "{name}: u at {k}");
        assert!(head2(&cn.eta) == co.eta, "{name}: eta^ at {k}");
        assert_eq!(
            cn.torque.clipped[..2],
            co.torque.clipped,
            "{name}: clip at {k}"
        );
        assert!(
            head2(&cn.reference.ddq) == co.reference.ddq,
            "{name}: qr'' at {k}"
        );
        plant.advance(t, &co.torque.u);
        (u, eta, ue, y_before) = (co.torque.u, co.eta, co.torque.u + co.eta, y);
        let values = [plant.arm.q, plant.arm.dq, u, eta];
        if values
            .iter()
            .flat_map(|v| v.iter())
            .any(|v| !v.is_finite() || v.abs() > 1e8)
        {
            eprintln!("{name}: diverged at tick {k}, equal until then");
            return false;
        }
    }
    true
}

#[test]
fn the_stages_run_every_builtin_scenario_as_the_const_generic_stages_do() {
    let mut whole = 0;
    for name in builtin_names() {
        let mut s = Scenario::load(name).unwrap();
        assert!(s.ticks >= TICKS, "{name}: shorter than the test");
        whole += usize::from(stages_are_identical(&s));
        s.controller.torque_limit = Some(Vector::<2>::new(300.0, 100.0));
        s.file.name = format!("{name} (limited)");
        whole += usize::from(stages_are_identical(&s));
    }
    // Only the two literal-P Lyapunov scenarios diverge (before the first restart).
    assert_eq!(whole, 2 * builtin_names().len() - 2);
}

/// The Lyapunov law (35) integrates every joint unless every joint is frozen (the
/// const-generic code's rule).
#[test]
fn the_lyapunov_law_holds_only_when_every_joint_is_frozen() {
    let model = branched();
    let n = model.nv();
    let mut arm = TreeDynamics::new(model);
    let gains = Gains::from_horizons(&[1e-2; 6]);
    let p = solve_lyapunov(&gains.a1(n), &DMatrix::identity(2 * n, 2 * n)).unwrap();
    let law = EstimatorLaw::lyapunov(n, &p, &DMatrix::identity(n, n));
    let mut rng = Rng::new(5);
    let x = State {
        q: rand_vec(&mut rng, n, 0.5),
        v: rand_vec(&mut rng, n, 0.5),
    };
    let r = RefPoint {
        q: JointVector::zeros(),
        dq: JointVector::zeros(),
        ddq: JointVector::zeros(),
    };
    let mut free = Estimator::new(n, law);
    let all = free.update(&mut arm, 1, H, &x, &r, &[false; MAX_JOINTS]);
    let mut held = Estimator::new(n, law);
    let mut frozen = [false; MAX_JOINTS];
    frozen[2] = true;
    let some = held.update(&mut arm, 1, H, &x, &r, &frozen);
    assert_eq!(some, all);
    let mut none = Estimator::new(n, law);
    let nothing = none.update(&mut arm, 1, H, &x, &r, &[true; MAX_JOINTS]);
    assert_eq!(nothing, JointVector::zeros());
}

/// The n-joint plant: its actuators hold a joint whose command is not finite (and count it
/// saturated), bound the others, and the arm at rest under its gravity torque stays.
#[test]
fn the_plant_applies_only_what_its_actuators_give() {
    let model = branched();
    let n = model.nv();
    let mut data = Data::new(&model);
    let q0 = JointVector::from_fn(|i, _| if i < n { 0.2 - 0.1 * i as f64 } else { 0.0 });
    let g = JointVector::from_fn(|i, _| {
        if i < n {
            rbd::gravity(&model, &mut data, &q0.as_slice()[..n])[i]
        } else {
            0.0
        }
    });
    let actuator = Actuator::new(n, &[1e3; 6], &[100.0; 6]);
    let mut plant = super::PlantStage::new(TreeDynamics::new(model), q0, actuator, g, H);
    let mut cmd = g;
    cmd[0] = f64::NAN;
    cmd[1] += 1.0;
    let a = plant.advance(0.0, &cmd);
    assert_eq!(a.u[0], g[0]);
    assert_eq!(a.u[1], g[1] + 100.0 * H);
    assert_eq!(a.saturated[..3], [true, true, false]);
    assert_eq!(plant.saturation.saturated[..3], [1, 1, 0]);
    let mut still = super::PlantStage::new(TreeDynamics::new(branched()), q0, actuator, g, H);
    for k in 0..100 {
        still.advance(k as f64 * H, &g);
    }
    assert!((still.q - q0).amax() < 1e-12, "{}", (still.q - q0).amax());
}

/// The controller stage with actuators: every command is within the limits and one rate
/// step of the one before, a saturated joint's integral state is held on the next tick,
/// and the saturation is counted.
#[test]
fn the_controller_commands_what_its_actuators_give() {
    let model = branched();
    let n = model.nv();
    let gains = Gains::from_horizons(&[1e-2; 6]);
    let l = JointVector::from_fn(|i, _| if i < n { 1.0 } else { 0.0 });
    let actuator = Actuator::new(n, &[5.0; 6], &[1000.0; 6]);
    let mut ctl = ControllerStage::new(
        TreeDynamics::new(model.clone()),
        Nmpc {
            gains,
            torque_limit: None,
        },
        Estimator::new(n, EstimatorLaw::Integral { l, gains }),
        Trajectory::Swing {
            center: JointVector::zeros(),
            amplitude: JointVector::from_fn(|i, _| if i < n { 0.5 } else { 0.0 }),
            omega: JointVector::from_fn(|i, _| if i < n { 2.0 } else { 0.0 }),
        },
        H,
    )
    .with_actuator(
        actuator,
        StateBounds::from_model(&model, 0.0),
        JointVector::zeros(),
    );
    let x = State {
        q: JointVector::from_fn(|i, _| if i < n { 0.3 } else { 0.0 }),
        v: JointVector::zeros(),
    };
    let mut prev = JointVector::zeros();
    for k in 0..200u64 {
        let z_before = ctl.estimator.z;
        let frozen = ctl.last_clipped;
        let c = ctl.update(k, k as f64 * H, &x);
        for i in 0..n {
            assert!(c.torque.u[i].abs() <= 5.0);
            assert!((c.torque.u[i] - prev[i]).abs() <= 1000.0 * H * (1.0 + 1e-9));
            if k >= 1 && frozen[i] {
                assert_eq!(ctl.estimator.z[i], z_before[i], "z_{i} at {k}");
            }
        }
        prev = c.torque.u;
    }
    assert!(ctl.saturation.ticks == 200 && ctl.saturation.saturated[0] > 100);
}

/// The loop in one process: a 6-joint tree held at a pose by the law, with a stall of 20
/// ticks on which the plant holds its torque and neither the observer nor the controller
/// runs; the torque meter sees every applied torque.
#[test]
fn the_loop_stalls_where_it_is_told_and_holds_the_torque() {
    let model = branched();
    let n = model.nv();
    let mut data = Data::new(&model);
    let q0 = JointVector::from_fn(|i, _| if i < n { 0.1 * i as f64 } else { 0.0 });
    let g = JointVector::from_fn(|i, _| {
        if i < n {
            rbd::gravity(&model, &mut data, &q0.as_slice()[..n])[i]
        } else {
            0.0
        }
    });
    let actuator = Actuator::new(n, &[], &[1e4; 6]);
    let gains = Gains::from_horizons(&[2e-2; 6]);
    let mut arm = ArmLoop {
        plant: super::PlantStage::new(TreeDynamics::new(model.clone()), q0, actuator, g, H),
        observer: ObserverStage {
            arm: TreeDynamics::new(model.clone()),
            observer: Observer::uniform(n, 1e4, 1e8),
            x: State {
                q: q0,
                v: JointVector::zeros(),
            },
            y_prev: None,
            h: H,
        },
        controller: ControllerStage::new(
            TreeDynamics::new(model.clone()),
            Nmpc {
                gains,
                torque_limit: None,
            },
            Estimator::new(n, EstimatorLaw::None),
            Trajectory::Swing {
                center: q0,
                amplitude: JointVector::zeros(),
                omega: JointVector::zeros(),
            },
            H,
        )
        .with_actuator(actuator, StateBounds::unbounded(n), g),
        stall: Some((50, 70)),
    };
    let mut meter = TorqueMeter::new(g, H);
    let (mut stalled, mut held) = (Vec::new(), None);
    let diverged = arm.run(200, 1e3, |t| {
        meter.push(&t.applied.u);
        if t.stalled {
            stalled.push(t.k);
            assert_eq!(
                *held.get_or_insert(t.applied.u),
                t.applied.u,
                "held at {}",
                t.k
            );
        }
    });
    assert_eq!(diverged, None);
    assert_eq!(stalled, (50..70).collect::<Vec<_>>());
    assert!(
        (arm.plant.q - q0).amax() < 1e-6,
        "{}",
        (arm.plant.q - q0).amax()
    );
    assert!(meter.max_rate[..n].iter().all(|&r| r <= 1e4 * (1.0 + 1e-9)));
    assert!(meter.max_torque[0] >= g[0].abs());
}
