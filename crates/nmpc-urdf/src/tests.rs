//! The project's model files through the loader: the paper's arm against its closed form,
//! the Panda's joints, limits and masses as its sources give them.

use std::path::PathBuf;

use nmpc_core::model::{ArmModel, TwoLinkArm};
use nmpc_core::rbd::{JointType, TreeArm};
use nmpc_core::Vector;

use super::*;

fn model_file(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(name)
}

/// Uniform numbers in [lo, hi) from a fixed seed (SplitMix64).
struct Rng(u64);

impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
    }
}

#[test]
fn the_two_link_urdf_matches_the_papers_closed_form_to_1e_12() {
    let model = load(&model_file("two-link.urdf"), &[]).unwrap();
    let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["shoulder", "elbow"]);
    let tree = TreeArm::<2>::new(model).unwrap();
    let paper = TwoLinkArm::paper_nominal();
    let mut rng = Rng(2024);
    for _ in 0..2000 {
        let mut v = || Vector::<2>::new(rng.uniform(-4.0, 4.0), rng.uniform(-4.0, 4.0));
        let (q, dq) = (v(), v() * 1.5);
        let tau = v() * 50.0;
        let (a, b) = (paper.dynamics(&q, &dq), tree.dynamics(&q, &dq));
        assert!(
            (a.d - b.d).abs().max() < 1e-12,
            "D at {q}: {} vs {}",
            a.d,
            b.d
        );
        assert!(
            (a.c * dq - b.c * dq).abs().max() < 1e-12,
            "C qd at {q} {dq}"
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
            (xa - xb).abs().max() < 1e-12,
            "qdd at {q} {dq} {tau}: {xa} vs {xb}"
        );
    }
}

#[test]
fn the_panda_has_its_datasheet_limits_and_gaz_masses() {
    let fingers = [
        ("panda_finger_joint1".to_string(), 0.02),
        ("panda_finger_joint2".to_string(), 0.02),
    ];
    let model = load(&model_file("panda.urdf"), &fingers).unwrap();
    assert_eq!(model.nv(), 7);
    assert_eq!(model.base_link, "panda_link0");
    let gaz = [
        4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522,
    ];
    for (i, j) in model.joints().iter().enumerate() {
        assert_eq!(j.name, format!("panda_joint{}", i + 1));
        assert_eq!(j.kind, JointType::Revolute);
        assert_eq!(j.parent, i.checked_sub(1));
        let (v, e) = if i < 4 { (2.175, 87.0) } else { (2.61, 12.0) };
        assert_eq!(j.limits.velocity, Some(v), "{}", j.name);
        assert_eq!(j.limits.effort, Some(e), "{}", j.name);
        if i < 6 {
            assert!(
                (j.mass_kg - gaz[i]).abs() < 1e-12,
                "{}: {}",
                j.name,
                j.mass_kg
            );
        }
    }
    assert_eq!(model.joints()[3].limits.position, Some([-3.0718, -0.0698]));
    assert_eq!(model.joints()[5].limits.position, Some([-0.0175, 3.7525]));
    // Link 7 carries the flange, the hand and the locked fingers.
    let j7 = &model.joints()[6];
    assert_eq!(
        j7.links,
        [
            "panda_link7",
            "panda_link8",
            "panda_hand",
            "panda_leftfinger",
            "panda_rightfinger"
        ]
    );
    assert!((j7.mass_kg - (0.735522 + 0.73 + 0.03)).abs() < 1e-12);

    let free = load(&model_file("panda.urdf"), &[]).unwrap();
    assert_eq!(free.nv(), 9);
    let f1 = &free.joints()[7];
    assert_eq!(
        (f1.name.as_str(), f1.kind),
        ("panda_finger_joint1", JointType::Prismatic)
    );
    assert_eq!(f1.parent, Some(6));
    assert_eq!(free.joints()[8].parent, Some(6));
    assert_eq!(f1.limits.position, Some([0.0, 0.04]));
}

#[test]
fn a_file_that_is_not_a_urdf_or_not_there_is_named() {
    let e = parse("<robot name='x'><link name='a'></robot>", "bad.urdf", &[]).unwrap_err();
    assert!(
        e.to_string().starts_with("bad.urdf: not a readable URDF"),
        "{e}"
    );
    let e = load(Path::new("/nonexistent/arm.urdf"), &[]).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("/nonexistent/arm.urdf: cannot read"),
        "{e}"
    );
    let e = load(Path::new("/tmp"), &[]).unwrap_err();
    assert_eq!(
        e.to_string(),
        "/tmp: not a regular file (a directory): refused"
    );
}
