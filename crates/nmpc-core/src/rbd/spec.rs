//! A robot as a file describes it, before any checking: links with optional inertials and
//! joints between them, in the file's order. The URDF loader (crate `nmpc-urdf`) fills it in;
//! [`crate::rbd::Model::build`] checks it and builds the kinematic tree. Kept apart from
//! any file format so that the checks and the tree are in this crate (no XML here) and a
//! test can describe a robot without writing a file.

/// A pose `<origin xyz rpy>`: translation, m, and roll-pitch-yaw, rad.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseSpec {
    /// Translation, m.
    pub xyz: [f64; 3],
    /// Roll, pitch, yaw about the fixed x, y, z axes, rad.
    pub rpy: [f64; 3],
}

/// A link's `<inertial>`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InertialSpec {
    /// The frame of the centre of mass in the link's frame.
    pub origin: PoseSpec,
    /// Mass, kg.
    pub mass: f64,
    /// The rotational inertia about the centre of mass in the inertial frame's axes,
    /// `[ixx, ixy, ixz, iyy, iyz, izz]`, kg m^2.
    pub inertia: [f64; 6],
}

/// A link.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkSpec {
    /// Its name.
    pub name: String,
    /// Its inertial, `None` when the file has none (a massless frame).
    pub inertial: Option<InertialSpec>,
}

/// A joint's type as the file names it (the ones the tree refuses too, so that it can
/// name them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointTypeSpec {
    /// Rotation about the axis within position limits.
    Revolute,
    /// Rotation about the axis without position limits.
    Continuous,
    /// Translation along the axis.
    Prismatic,
    /// No motion.
    Fixed,
    /// Six degrees of freedom (refused: the tree is fixed-base).
    Floating,
    /// Motion in a plane (refused).
    Planar,
    /// A ball joint (refused).
    Spherical,
}

impl JointTypeSpec {
    /// URDF's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            Self::Revolute => "revolute",
            Self::Continuous => "continuous",
            Self::Prismatic => "prismatic",
            Self::Fixed => "fixed",
            Self::Floating => "floating",
            Self::Planar => "planar",
            Self::Spherical => "spherical",
        }
    }
}

/// A joint's `<limit>`, as written (URDF 1.0 gives 0 for what it leaves out).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LimitSpec {
    /// Lower position limit, rad or m.
    pub lower: f64,
    /// Upper position limit, rad or m.
    pub upper: f64,
    /// Effort limit, N m or N.
    pub effort: f64,
    /// Velocity limit, rad/s or m/s.
    pub velocity: f64,
}

/// A joint.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Its name.
    pub name: String,
    /// Its type.
    pub kind: JointTypeSpec,
    /// The joint frame in the parent link's frame.
    pub origin: PoseSpec,
    /// The parent link's name.
    pub parent: String,
    /// The child link's name.
    pub child: String,
    /// The axis in the joint frame (URDF's default is x).
    pub axis: [f64; 3],
    /// Its limits, if the file gives them.
    pub limit: Option<LimitSpec>,
    /// `<dynamics damping friction>`: viscous damping (N m s/rad or N s/m) and Coulomb
    /// friction (N m or N), 0 when absent.
    pub damping: f64,
    /// Coulomb friction, N m or N.
    pub friction: f64,
    /// The joint it mimics, if any (refused unless this joint is locked).
    pub mimic: Option<String>,
}

/// A whole robot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RobotSpec {
    /// The robot's name.
    pub name: String,
    /// Its links, in the file's order.
    pub links: Vec<LinkSpec>,
    /// Its joints, in the file's order (which orders a link's children).
    pub joints: Vec<JointSpec>,
}

impl InertialSpec {
    /// This inertial with a point mass `mass` (kg) at `at` (m, in the link's frame) added:
    /// the centre of mass moves to the weighted mean, and the inertia about it is the sum
    /// of both bodies' by the parallel-axis theorem, in the link's axes (rpy 0).
    pub fn with_point_mass(&self, mass: f64, at: [f64; 3]) -> Self {
        use super::spatial::{rotation_rpy, Mat3, Vec3};
        let [xx, xy, xz, yy, yz, zz] = self.inertia;
        let own = Mat3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz);
        let r = rotation_rpy(&self.origin.rpy);
        let own = r * own * r.transpose();
        let (m0, c0, p) = (self.mass, Vec3::from(self.origin.xyz), Vec3::from(at));
        let m = m0 + mass;
        if m <= 0.0 {
            return *self;
        }
        let c = (c0 * m0 + p * mass) / m;
        let shift = |d: Vec3| Mat3::identity() * d.norm_squared() - d * d.transpose();
        let i = own + shift(c0 - c) * m0 + shift(p - c) * mass;
        Self {
            origin: PoseSpec {
                xyz: [c.x, c.y, c.z],
                rpy: [0.0; 3],
            },
            mass: m,
            inertia: [
                i[(0, 0)],
                i[(0, 1)],
                i[(0, 2)],
                i[(1, 1)],
                i[(1, 2)],
                i[(2, 2)],
            ],
        }
    }
}

#[cfg(test)]
mod point_mass_tests {
    use super::*;

    #[test]
    fn a_point_mass_moves_the_centre_and_adds_its_parallel_axis_inertia() {
        let body = InertialSpec {
            origin: PoseSpec {
                xyz: [0.0, 0.0, 0.0],
                rpy: [0.0, 0.0, std::f64::consts::FRAC_PI_2],
            },
            mass: 1.0,
            inertia: [2.0, 0.0, 0.0, 1.0, 0.0, 3.0],
        };
        let b = body.with_point_mass(1.0, [0.0, 0.0, 2.0]);
        assert_eq!(b.mass, 2.0);
        assert!((b.origin.xyz[2] - 1.0).abs() < 1e-15, "{b:?}");
        // The yaw of 90 degrees swaps ixx and iyy in the link's axes; each mass 1 m off the
        // new centre on z adds 1 kg m^2 about x and y, none about z.
        let want = [1.0 + 2.0, 0.0, 0.0, 2.0 + 2.0, 0.0, 3.0];
        for (got, want) in b.inertia.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{b:?}");
        }
        assert_eq!(body.with_point_mass(0.0, [0.0; 3]).mass, 1.0);
    }
}
