//! The tree's dynamics checked against the paper's closed form, against each other (RNEA,
//! CRBA, C qd, the C matrix, Cholesky and ABA forward dynamics, the potential) on a branched
//! tree with unaligned axes and prismatic joints, and every refusal of [`Model::build`].

use super::spec::*;
use super::*;
use crate::model::{ArmModel, TwoLinkArm};
use crate::Vector;

/// A small deterministic generator (xorshift64*), so that the tests need no crate.
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }
    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let u = (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * u
    }
    fn vec(&mut self, n: usize, r: f64) -> Vec<f64> {
        (0..n).map(|_| self.uniform(-r, r)).collect()
    }
}

fn link(name: &str, inertial: Option<InertialSpec>) -> LinkSpec {
    LinkSpec {
        name: name.into(),
        inertial,
    }
}

fn inertial(mass: f64, com: [f64; 3], i: [f64; 6]) -> Option<InertialSpec> {
    Some(InertialSpec {
        origin: PoseSpec {
            xyz: com,
            rpy: [0.0; 3],
        },
        mass,
        inertia: i,
    })
}

fn joint(name: &str, kind: JointTypeSpec, parent: &str, child: &str) -> JointSpec {
    JointSpec {
        name: name.into(),
        kind,
        origin: PoseSpec::default(),
        parent: parent.into(),
        child: child.into(),
        axis: [0.0, 0.0, 1.0],
        limit: None,
        damping: 0.0,
        friction: 0.0,
        mimic: None,
    }
}

/// The paper's arm as a tree: both axes -y (so a positive angle lifts the link from the
/// horizontal x axis towards +z, against gravity -z), rods along x.
pub(crate) fn two_link_spec() -> RobotSpec {
    let rod = |m: f64, i: f64| inertial(m, [0.5, 0.0, 0.0], [0.01, 0.0, 0.0, i, 0.0, i]);
    let mut j1 = joint("shoulder", JointTypeSpec::Continuous, "base", "link1");
    j1.axis = [0.0, -1.0, 0.0];
    let mut j2 = joint("elbow", JointTypeSpec::Continuous, "link1", "link2");
    j2.axis = [0.0, -1.0, 0.0];
    j2.origin.xyz = [1.0, 0.0, 0.0];
    RobotSpec {
        name: "two-link".into(),
        links: vec![
            link("base", None),
            link("link1", rod(10.0, 10.0 / 12.0)),
            link("link2", rod(5.0, 5.0 / 12.0)),
        ],
        joints: vec![j1, j2],
    }
}

/// A branched tree of 6 moving joints: unaligned axes, a prismatic joint, fixed joints with
/// rotated origins (one carrying mass), a locked joint, rotated inertials.
fn branched_spec() -> RobotSpec {
    let body = |m: f64, c: [f64; 3]| {
        let mut s = inertial(m, c, [0.05, 0.004, -0.003, 0.04, 0.002, 0.03]).unwrap();
        s.origin.rpy = [0.3, -0.2, 0.9];
        Some(s)
    };
    let pose = |xyz: [f64; 3], rpy: [f64; 3]| PoseSpec { xyz, rpy };
    let mut js = vec![
        joint("j1", JointTypeSpec::Revolute, "base", "a"),
        joint("j2", JointTypeSpec::Revolute, "a", "b"),
        joint("f1", JointTypeSpec::Fixed, "b", "b_tool"),
        joint("j3", JointTypeSpec::Prismatic, "b_tool", "c"),
        joint("j4", JointTypeSpec::Continuous, "a", "d"),
        joint("lock", JointTypeSpec::Revolute, "d", "e"),
        joint("j5", JointTypeSpec::Revolute, "e", "f"),
        joint("j6", JointTypeSpec::Revolute, "b", "g"),
    ];
    let axes = [
        [0.0, 0.0, 1.0],
        [1.0, 2.0, -0.5],
        [0.0, 0.0, 1.0],
        [0.3, -1.0, 0.2],
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [-1.0, 1.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    let origins = [
        pose([0.0, 0.0, 0.3], [0.0, 0.0, 0.4]),
        pose([0.1, 0.0, 0.2], [0.5, 0.0, 0.0]),
        pose([0.0, 0.2, 0.1], [0.0, 1.2, -0.3]),
        pose([0.05, 0.0, 0.0], [0.0, 0.0, 0.0]),
        pose([-0.2, 0.1, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
        pose([0.0, 0.0, 0.25], [0.0, 0.0, 0.0]),
        pose([0.1, -0.1, 0.1], [0.2, 0.3, 0.4]),
        pose([0.0, -0.3, 0.0], [0.0, -0.7, 0.0]),
    ];
    for ((j, a), o) in js.iter_mut().zip(axes).zip(origins) {
        j.axis = a;
        j.origin = o;
    }
    RobotSpec {
        name: "branched".into(),
        links: vec![
            link(
                "base",
                inertial(3.0, [0.0; 3], [0.1, 0.0, 0.0, 0.1, 0.0, 0.1]),
            ),
            link("a", body(2.0, [0.0, 0.1, 0.1])),
            link("b", body(1.5, [0.2, 0.0, 0.0])),
            link("b_tool", body(0.5, [0.0, 0.0, 0.05])),
            link("c", body(0.7, [0.0, 0.0, 0.1])),
            link("d", body(1.1, [0.1, 0.1, 0.0])),
            link("e", body(0.4, [0.0, 0.05, 0.0])),
            link("f", body(0.3, [0.0, 0.0, 0.08])),
            link("g", body(0.9, [0.05, -0.05, 0.0])),
        ],
        joints: js,
    }
}

pub(crate) fn branched() -> Model {
    Model::build(&branched_spec(), &[("lock".into(), 0.7)]).unwrap()
}

fn max_abs(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

#[test]
fn the_paper_arm_as_a_tree_matches_its_closed_form() {
    let paper = TwoLinkArm::paper_nominal();
    let tree = TreeArm::<2>::new(Model::build(&two_link_spec(), &[]).unwrap()).unwrap();
    let mut rng = Rng::new(7);
    for _ in 0..1000 {
        let q = Vector::<2>::new(rng.uniform(-4.0, 4.0), rng.uniform(-4.0, 4.0));
        let dq = Vector::<2>::new(rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0));
        let tau = Vector::<2>::new(rng.uniform(-200.0, 200.0), rng.uniform(-80.0, 80.0));
        let (a, b) = (paper.dynamics(&q, &dq), tree.dynamics(&q, &dq));
        assert!(
            (a.d - b.d).abs().max() < 1e-12,
            "D at {q}: {} vs {}",
            a.d,
            b.d
        );
        assert!(
            (a.c * dq - b.c * dq).abs().max() < 1e-12,
            "C qd at {q}, {dq}"
        );
        assert!(
            (a.c - b.c).abs().max() < 1e-12,
            "C at {q}, {dq}: {} vs {}",
            a.c,
            b.c
        );
        assert!(
            (a.g - b.g).abs().max() < 1e-12,
            "G at {q}: {} vs {}",
            a.g,
            b.g
        );
        let (xa, xb) = (
            paper.acceleration(&q, &dq, &tau).unwrap(),
            tree.acceleration(&q, &dq, &tau).unwrap(),
        );
        assert!(
            (xa - xb).abs().max() < 1e-12 * xa.abs().max().max(1.0),
            "qdd {xa} vs {xb}"
        );
        let dv = paper.potential_energy(&q) - tree.potential_energy(&q);
        assert!(dv.abs() < 1e-12, "V differs by {dv}");
    }
}

#[test]
fn rnea_is_m_qdd_plus_c_qd_plus_g_and_both_forward_dynamics_invert_it() {
    let model = branched();
    assert_eq!(model.nv(), 6);
    let n = model.nv();
    let mut data = Data::new(&model);
    let mut rng = Rng::new(11);
    for _ in 0..500 {
        let (q, qd, qdd) = (rng.vec(n, 3.0), rng.vec(n, 2.0), rng.vec(n, 5.0));
        let tau = rnea(&model, &mut data, &q, &qd, &qdd).to_vec();
        crba(&model, &mut data, &q);
        let m = data.m;
        assert_eq!(m, m.transpose(), "M symmetric");
        let g = gravity(&model, &mut data, &q).to_vec();
        let cqd = coriolis(&model, &mut data, &q, &qd).to_vec();
        coriolis_matrix(&model, &mut data, &q, &qd);
        for i in 0..n {
            let mq: f64 = (0..n).map(|j| m[(i, j)] * qdd[j]).sum();
            let cq: f64 = (0..n).map(|j| data.c[(i, j)] * qd[j]).sum();
            assert!((mq + cqd[i] + g[i] - tau[i]).abs() < 1e-12 * max_abs(&tau).max(1.0));
            assert!((cq - cqd[i]).abs() < 1e-12 * max_abs(&cqd).max(1.0), "C qd");
        }
        let chol = forward_dynamics(&model, &mut data, &q, &qd, &tau)
            .unwrap()
            .to_vec();
        let ab = aba(&model, &mut data, &q, &qd, &tau).unwrap().to_vec();
        for i in 0..n {
            assert!(
                (chol[i] - qdd[i]).abs() < 1e-10,
                "Cholesky {chol:?} vs {qdd:?}"
            );
            assert!((ab[i] - qdd[i]).abs() < 1e-10, "ABA {ab:?} vs {qdd:?}");
        }
    }
}

#[test]
fn m_dot_minus_two_c_is_skew_and_g_is_the_gradient_of_the_potential() {
    let model = branched();
    let n = model.nv();
    let mut data = Data::new(&model);
    let mut rng = Rng::new(5);
    let h = 1e-6;
    for _ in 0..100 {
        let (q, qd) = (rng.vec(n, 3.0), rng.vec(n, 2.0));
        let step = |s: f64| {
            q.iter()
                .zip(&qd)
                .map(|(a, b)| a + s * b)
                .collect::<Vec<_>>()
        };
        crba(&model, &mut data, &step(h));
        let mp = data.m;
        crba(&model, &mut data, &step(-h));
        let m_dot = (mp - data.m) / (2.0 * h);
        coriolis_matrix(&model, &mut data, &q, &qd);
        let nmat = m_dot - data.c * 2.0;
        let sym = nmat + nmat.transpose();
        assert!(sym.abs().max() < 1e-6, "N + N^T = {sym}");
        let g = gravity(&model, &mut data, &q).to_vec();
        for i in 0..n {
            let mut qp = q.clone();
            qp[i] += h;
            let mut qm = q.clone();
            qm[i] -= h;
            let grad = (potential_energy(&model, &mut data, &qp)
                - potential_energy(&model, &mut data, &qm))
                / (2.0 * h);
            assert!((grad - g[i]).abs() < 1e-6, "dV/dq{i} {grad} vs g {}", g[i]);
        }
    }
}

#[test]
fn the_tree_is_ordered_depth_first_and_fixed_and_locked_bodies_are_merged() {
    let model = branched();
    let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["j1", "j2", "j3", "j6", "j4", "j5"]);
    let parents: Vec<Option<usize>> = (0..6).map(|i| model.parent(i)).collect();
    assert_eq!(parents, [None, Some(0), Some(1), Some(1), Some(0), Some(4)]);
    let j2 = &model.joints()[1];
    assert_eq!(j2.links, ["b", "b_tool"]);
    assert!((j2.mass_kg - 2.0).abs() < 1e-15);
    assert_eq!(model.joints()[4].links, ["d", "e"]);
    let axis = model.joints()[1].axis;
    let norm = (1.0f64 + 4.0 + 0.25).sqrt();
    assert_eq!(axis, [1.0 / norm, 2.0 / norm, -0.5 / norm]);
    assert!((model.mass_kg() - 7.4).abs() < 1e-12);
}

#[test]
fn a_fixed_joint_splitting_a_body_and_a_locked_joint_change_nothing() {
    // One rod, or the same rod as two halves joined by a fixed joint.
    let whole = two_link_spec();
    let mut split = whole.clone();
    split.links[2].inertial = inertial(2.5, [0.25, 0.0, 0.0], [0.005, 0.0, 0.0, 0.1, 0.0, 0.1]);
    split.links.push(link(
        "link2b",
        inertial(2.5, [0.0, 0.0, 0.25], [0.1, 0.0, 0.0, 0.1, 0.0, 0.005]),
    ));
    let mut f = joint("weld", JointTypeSpec::Fixed, "link2", "link2b");
    f.origin = PoseSpec {
        xyz: [0.5, 0.0, 0.0],
        rpy: [0.0, std::f64::consts::FRAC_PI_2, 0.0],
    };
    split.joints.push(f);
    // Moments: halves of a rod of 5 kg with I = 5/12 about its centre: each 2.5 kg, at 0.25
    // from the centre, I_half = I/2 - 2.5 * 0.25^2 = 0.052083...; the welded half's frame is
    // turned by pi/2 about y, so its rod axis is its z.
    let i_half = 5.0 / 24.0 - 2.5 * 0.0625;
    split.links[2].inertial.as_mut().unwrap().inertia = [0.005, 0.0, 0.0, i_half, 0.0, i_half];
    split.links[3].inertial.as_mut().unwrap().inertia = [i_half, 0.0, 0.0, i_half, 0.0, 0.005];
    split.links[3].inertial.as_mut().unwrap().origin.xyz = [0.0, 0.0, 0.25];
    let a = TreeArm::<2>::new(Model::build(&whole, &[]).unwrap()).unwrap();
    let b = TreeArm::<2>::new(Model::build(&split, &[]).unwrap()).unwrap();
    let q = Vector::<2>::new(0.3, -1.2);
    let dq = Vector::<2>::new(0.7, 2.0);
    let (da, db) = (a.dynamics(&q, &dq), b.dynamics(&q, &dq));
    assert!((da.d - db.d).abs().max() < 1e-12, "{} vs {}", da.d, db.d);
    assert!((da.g - db.g).abs().max() < 1e-12);
    assert!((da.c * dq - db.c * dq).abs().max() < 1e-12);

    // The elbow locked at 0.4 is the shoulder alone carrying a bent arm: its D11 is the
    // paper's at q2 = 0.4.
    let locked = Model::build(&whole, &[("elbow".into(), 0.4)]).unwrap();
    let one = TreeArm::<1>::new(locked).unwrap();
    let paper = TwoLinkArm::paper_nominal().inertia(&Vector::<2>::new(0.3, 0.4));
    let d = one.inertia(&Vector::<1>::new(0.3));
    assert!((d[(0, 0)] - paper[(0, 0)]).abs() < 1e-12);
    assert_eq!(one.model().joints()[0].links, ["link1", "link2"]);
}

fn refused(spec: &RobotSpec, locked: &[(&str, f64)]) -> String {
    let locked: Vec<(String, f64)> = locked.iter().map(|(n, v)| (n.to_string(), *v)).collect();
    Model::build(spec, &locked).unwrap_err().to_string()
}

#[test]
fn every_bad_tree_is_refused_naming_the_link_or_joint() {
    let mut s = two_link_spec();
    s.joints[1].kind = JointTypeSpec::Floating;
    assert!(refused(&s, &[]).contains("joint `elbow`: type `floating`"));
    s.joints[1].kind = JointTypeSpec::Planar;
    assert!(refused(&s, &[]).contains("joint `elbow`: type `planar`"));

    let mut s = two_link_spec();
    s.joints[1].mimic = Some("shoulder".into());
    assert!(refused(&s, &[]).contains("joint `elbow` mimics `shoulder`"));
    assert!(
        Model::build(&s, &[("elbow".into(), 0.0)]).is_ok(),
        "a locked mimic joint is fine"
    );

    let mut s = two_link_spec();
    s.joints
        .push(joint("loop", JointTypeSpec::Fixed, "link2", "link1"));
    let e = refused(&s, &[]);
    assert!(
        e.contains("link `link1` has two parents: joints `shoulder` and `loop`"),
        "{e}"
    );

    let mut s = two_link_spec();
    s.joints[0].child = "link2".into();
    s.joints[1].parent = "link2".into();
    s.joints[1].child = "link1".into();
    s.joints
        .push(joint("back", JointTypeSpec::Fixed, "link1", "link2"));
    let e = refused(&s, &[]);
    assert!(e.contains("has two parents"), "{e}");

    // A cycle with no second parent: base is a root, link1 <-> link2 a loop.
    let mut s = two_link_spec();
    s.joints[0] = joint("cycle", JointTypeSpec::Fixed, "link2", "link1");
    let e = refused(&s, &[]);
    assert!(e.contains("closed loop: links `link1`, `link2`"), "{e}");

    let mut s = two_link_spec();
    s.links.push(link("stray", None));
    let e = refused(&s, &[]);
    assert!(
        e.contains("more than one root: links `base`, `stray`"),
        "{e}"
    );

    let mut s = two_link_spec();
    s.links[2].inertial = None;
    let e = refused(&s, &[]);
    assert!(
        e.contains("link `link2`: no <inertial>") && e.contains("joint `elbow`"),
        "{e}"
    );

    let mut s = two_link_spec();
    s.links[1].inertial.as_mut().unwrap().mass = -1.0;
    assert!(refused(&s, &[]).contains("link `link1`: non-physical inertial: mass -1 kg <= 0"));
    s.links[1].inertial.as_mut().unwrap().mass = 0.0;
    assert!(refused(&s, &[]).contains("link `link1`: non-physical inertial: mass 0 kg <= 0"));

    let mut s = two_link_spec();
    s.links[1].inertial.as_mut().unwrap().inertia = [1.0, 2.0, 0.0, 1.0, 0.0, 1.0];
    let e = refused(&s, &[]);
    assert!(
        e.contains("link `link1`") && e.contains("not positive definite"),
        "{e}"
    );
    s.links[1].inertial.as_mut().unwrap().inertia = [0.1, 0.0, 0.0, 0.1, 0.0, 0.5];
    let e = refused(&s, &[]);
    assert!(
        e.contains("link `link1`") && e.contains("triangle inequality"),
        "{e}"
    );

    let mut s = two_link_spec();
    s.joints[1].axis = [0.0; 3];
    assert!(refused(&s, &[]).contains("joint `elbow`: axis = [0.0, 0.0, 0.0]"));

    let mut s = two_link_spec();
    s.joints[1].parent = "nowhere".into();
    assert!(refused(&s, &[]).contains("joint `elbow`: its parent link `nowhere` does not exist"));

    let s = two_link_spec();
    assert!(refused(&s, &[("wrist", 0.0)]).contains("locked joint `wrist`: no joint"));
    let e = refused(&s, &[("shoulder", 0.0), ("elbow", 0.0)]);
    assert!(e.contains("no moving joint"), "{e}");
}

#[test]
fn more_than_twelve_moving_joints_are_refused_naming_the_thirteenth() {
    let mut s = RobotSpec {
        name: "snake".into(),
        links: vec![link("l0", None)],
        joints: vec![],
    };
    for i in 1..=13 {
        s.links.push(link(
            &format!("l{i}"),
            inertial(1.0, [0.0, 0.0, 0.1], [0.01, 0.0, 0.0, 0.01, 0.0, 0.01]),
        ));
        s.joints.push(joint(
            &format!("j{i}"),
            JointTypeSpec::Revolute,
            &format!("l{}", i - 1),
            &format!("l{i}"),
        ));
    }
    let e = refused(&s, &[]);
    assert!(
        e.contains("joint `j13` is moving joint 13: more than 12"),
        "{e}"
    );
    let m = Model::build(&s, &[("j13".into(), 0.0)]).unwrap();
    assert_eq!(m.nv(), MAX_JOINTS);
    let mut data = Data::new(&m);
    let z = [0.1; MAX_JOINTS];
    let t = rnea(&m, &mut data, &z, &z, &z).to_vec();
    let qdd = aba(&m, &mut data, &z, &z, &t).unwrap();
    assert!(qdd.iter().all(|v| (v - 0.1).abs() < 1e-9), "{qdd:?}");
}

#[test]
fn tree_arm_refuses_another_joint_count() {
    let m = Model::build(&two_link_spec(), &[]).unwrap();
    let e = TreeArm::<3>::new(m).unwrap_err();
    assert_eq!(
        e.to_string(),
        "the model has 2 moving joints, the code using it 3"
    );
}

#[test]
fn inertia_solve_inverts_m() {
    let m = branched();
    let n = m.nv();
    let mut data = Data::new(&m);
    let mut rng = Rng::new(5);
    for _ in 0..100 {
        let q = rng.vec(n, 2.0);
        let b = rng.vec(n, 10.0);
        let x = inertia_solve(&m, &mut data, &q, &b).unwrap().to_vec();
        crba(&m, &mut data, &q);
        for i in 0..n {
            let mx: f64 = (0..n).map(|j| data.m[(i, j)] * x[j]).sum();
            assert!(
                (mx - b[i]).abs() < 1e-12 * max_abs(&b).max(1.0),
                "{mx} vs {}",
                b[i]
            );
        }
    }
}
