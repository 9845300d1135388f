//! Spatial algebra (Featherstone's, in the form Pinocchio uses): rigid transforms, motion and
//! force vectors, rigid-body inertias. Every operation is on stack values of nalgebra's
//! fixed-size types, so that the algorithms built on them never allocate.
//!
//! Conventions: a spatial vector is (angular; linear), taken at the origin of the frame it
//! is expressed in. A [`Transform`] `a_X_b` maps coordinates of frame b into frame a
//! (`x_a = rot * x_b + trans`): the placement of b in a.

use nalgebra::{Matrix3, Vector3};

/// A 3-vector of f64.
pub type Vec3 = Vector3<f64>;
/// A 3x3 matrix of f64.
pub type Mat3 = Matrix3<f64>;

/// The cross-product matrix `[v]x` (`[v]x w = v x w`).
#[inline]
pub fn skew(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The rotation of URDF's `rpy` attribute: `Rz(yaw) Ry(pitch) Rx(roll)` (fixed axes x, y, z).
pub fn rotation_rpy(rpy: &[f64; 3]) -> Mat3 {
    let (sr, cr) = rpy[0].sin_cos();
    let (sp, cp) = rpy[1].sin_cos();
    let (sy, cy) = rpy[2].sin_cos();
    Mat3::new(
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    )
}

/// The rotation by `angle` about the unit vector `axis` (Rodrigues).
pub fn rotation_axis_angle(axis: &Vec3, angle: f64) -> Mat3 {
    let (s, c) = angle.sin_cos();
    let k = skew(axis);
    Mat3::identity() + k * s + k * k * (1.0 - c)
}

/// A rotation whose third column is the unit vector `axis`: the frame in which a joint
/// about (or along) `axis` turns about (moves along) z. Built from cross products with the
/// coordinate axis least aligned with `axis`, so that an axis along a coordinate direction
/// gives a matrix of exact 0s and +-1s (no rounding from a cosine of pi/2).
pub fn rotation_z_to(axis: &Vec3) -> Mat3 {
    let a = axis.abs();
    let e = if a.x <= a.y && a.x <= a.z {
        Vec3::x()
    } else if a.y <= a.z {
        Vec3::y()
    } else {
        Vec3::z()
    };
    let x = e.cross(axis).normalize();
    let y = axis.cross(&x);
    Mat3::from_columns(&[x, y, *axis])
}

/// A rigid transform `a_X_b`: the placement of frame b in frame a.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Rotation: the columns are b's axes in a's coordinates.
    pub rot: Mat3,
    /// b's origin in a's coordinates.
    pub trans: Vec3,
}

impl Default for Transform {
    fn default() -> Self {
        Self::identity()
    }
}

impl Transform {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rot: Mat3::identity(),
            trans: Vec3::zeros(),
        }
    }

    /// URDF's `<origin xyz rpy>`.
    pub fn from_xyz_rpy(xyz: &[f64; 3], rpy: &[f64; 3]) -> Self {
        Self {
            rot: rotation_rpy(rpy),
            trans: Vec3::from(*xyz),
        }
    }

    /// A pure rotation.
    pub fn rotation(rot: Mat3) -> Self {
        Self {
            rot,
            trans: Vec3::zeros(),
        }
    }

    /// `self * other`: `a_X_b * b_X_c = a_X_c`.
    #[inline]
    pub fn compose(&self, other: &Transform) -> Transform {
        Transform {
            rot: self.rot * other.rot,
            trans: self.rot * other.trans + self.trans,
        }
    }

    /// The inverse `b_X_a`.
    pub fn inverse(&self) -> Transform {
        let rt = self.rot.transpose();
        Transform {
            rot: rt,
            trans: -(rt * self.trans),
        }
    }

    /// A point of b in a's coordinates.
    #[inline]
    pub fn point(&self, p: &Vec3) -> Vec3 {
        self.rot * p + self.trans
    }

    /// A motion vector of b expressed in a.
    #[inline]
    pub fn act_motion(&self, m: &Motion) -> Motion {
        let w = self.rot * m.w;
        Motion {
            w,
            v: self.rot * m.v + self.trans.cross(&w),
        }
    }

    /// A motion vector of a expressed in b.
    #[inline]
    pub fn inv_act_motion(&self, m: &Motion) -> Motion {
        let rt = self.rot.transpose();
        Motion {
            w: rt * m.w,
            v: rt * (m.v - self.trans.cross(&m.w)),
        }
    }

    /// A force vector of b expressed in a.
    #[inline]
    pub fn act_force(&self, f: &Force) -> Force {
        let lin = self.rot * f.f;
        Force {
            n: self.rot * f.n + self.trans.cross(&lin),
            f: lin,
        }
    }

    /// A rigid-body inertia of b expressed in a.
    #[inline]
    pub fn act_inertia(&self, y: &Inertia) -> Inertia {
        let h = self.rot * y.h;
        let p = &self.trans;
        let ir = self.rot * y.i * self.rot.transpose();
        // I_a = R I R^T - [h]x[p]x - [p]x[h]x - m [p]x[p]x, with h = R h_b (see `Inertia`).
        let (sp, sh) = (skew(p), skew(&h));
        Inertia {
            m: y.m,
            h: h + p * y.m,
            i: ir - sh * sp - sp * sh - sp * sp * y.m,
        }
    }
}

/// A spatial motion vector (a twist or an acceleration): angular `w`, linear `v`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Motion {
    /// Angular part, rad/s (rad/s^2).
    pub w: Vec3,
    /// Linear part at the frame's origin, m/s (m/s^2).
    pub v: Vec3,
}

impl Motion {
    /// Zero.
    pub fn zero() -> Self {
        Self::default()
    }

    /// `self x m`, the motion cross product.
    #[inline]
    pub fn cross_motion(&self, m: &Motion) -> Motion {
        Motion {
            w: self.w.cross(&m.w),
            v: self.w.cross(&m.v) + self.v.cross(&m.w),
        }
    }

    /// `self x* f`, the force cross product.
    #[inline]
    pub fn cross_force(&self, f: &Force) -> Force {
        Force {
            n: self.w.cross(&f.n) + self.v.cross(&f.f),
            f: self.w.cross(&f.f),
        }
    }

    /// Componentwise sum.
    #[inline]
    pub fn add(&self, m: &Motion) -> Motion {
        Motion {
            w: self.w + m.w,
            v: self.v + m.v,
        }
    }

    /// Scaled by `s`.
    #[inline]
    pub fn scale(&self, s: f64) -> Motion {
        Motion {
            w: self.w * s,
            v: self.v * s,
        }
    }

    /// The pairing `<self, f>` (power).
    #[inline]
    pub fn dot(&self, f: &Force) -> f64 {
        self.w.dot(&f.n) + self.v.dot(&f.f)
    }
}

/// A spatial force vector (a wrench or a momentum): moment `n` about the frame's origin,
/// force `f`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Force {
    /// Moment, N m.
    pub n: Vec3,
    /// Force, N.
    pub f: Vec3,
}

impl Force {
    /// Zero.
    pub fn zero() -> Self {
        Self::default()
    }

    /// Componentwise sum.
    #[inline]
    pub fn add(&self, o: &Force) -> Force {
        Force {
            n: self.n + o.n,
            f: self.f + o.f,
        }
    }

    /// Componentwise difference.
    #[inline]
    pub fn sub(&self, o: &Force) -> Force {
        Force {
            n: self.n - o.n,
            f: self.f - o.f,
        }
    }
}

/// A rigid-body inertia about a frame's origin, stored as mass `m`, first moment
/// `h = m c` (c the centre of mass) and rotational inertia `i` about the origin (not the
/// centre of mass): the form in which two bodies' inertias add by adding their fields, and
/// in which `I v` costs two 3x3 products.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Inertia {
    /// Mass, kg.
    pub m: f64,
    /// First moment of mass m c, kg m.
    pub h: Vec3,
    /// Rotational inertia about the frame's origin, kg m^2.
    pub i: Mat3,
}

impl Inertia {
    /// Zero (a massless frame).
    pub fn zero() -> Self {
        Self::default()
    }

    /// From URDF's terms: mass, centre of mass and the rotational inertia about the centre of
    /// mass (in the same frame's axes).
    pub fn from_com(m: f64, com: &Vec3, i_com: &Mat3) -> Self {
        let sc = skew(com);
        Self {
            m,
            h: com * m,
            i: i_com - sc * sc * m,
        }
    }

    /// The centre of mass (the origin for a massless frame).
    pub fn com(&self) -> Vec3 {
        if self.m > 0.0 {
            self.h / self.m
        } else {
            Vec3::zeros()
        }
    }

    /// The rotational inertia about the centre of mass.
    pub fn inertia_about_com(&self) -> Mat3 {
        let c = self.com();
        let sc = skew(&c);
        self.i + sc * sc * self.m
    }

    /// The sum of two inertias about the same frame.
    #[inline]
    pub fn add(&self, o: &Inertia) -> Inertia {
        Inertia {
            m: self.m + o.m,
            h: self.h + o.h,
            i: self.i + o.i,
        }
    }

    /// The momentum `I v` of this body moving with twist `v`.
    #[inline]
    pub fn mul_motion(&self, v: &Motion) -> Force {
        Force {
            n: self.i * v.w + self.h.cross(&v.v),
            f: v.v * self.m - self.h.cross(&v.w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transform() -> Transform {
        Transform::from_xyz_rpy(&[0.1, -0.3, 0.7], &[0.4, -1.1, 2.3])
    }

    #[test]
    fn rotations_are_orthonormal_and_rodrigues_matches_rpy() {
        let r = rotation_rpy(&[0.4, -1.1, 2.3]);
        assert!((r * r.transpose() - Mat3::identity()).abs().max() < 1e-15);
        assert!((r.determinant() - 1.0).abs() < 1e-15);
        let rx = rotation_axis_angle(&Vec3::x(), 0.4);
        let ry = rotation_axis_angle(&Vec3::y(), -1.1);
        let rz = rotation_axis_angle(&Vec3::z(), 2.3);
        assert!((rz * ry * rx - r).abs().max() < 1e-15);
        for axis in [
            Vec3::x(),
            -Vec3::y(),
            Vec3::z(),
            -Vec3::z(),
            Vec3::new(1.0, 2.0, -3.0).normalize(),
        ] {
            let a = rotation_z_to(&axis);
            assert!((a * a.transpose() - Mat3::identity()).abs().max() < 1e-15);
            assert!((a.determinant() - 1.0).abs() < 1e-15);
            assert_eq!(a.column(2), axis);
        }
    }

    #[test]
    fn transforms_compose_invert_and_move_vectors_consistently() {
        let x = transform();
        let y = Transform::from_xyz_rpy(&[-0.5, 0.2, 0.0], &[0.0, 0.3, -0.2]);
        let p = Vec3::new(0.3, 0.2, -0.9);
        assert!((x.compose(&y).point(&p) - x.point(&y.point(&p))).norm() < 1e-15);
        assert!((x.inverse().point(&x.point(&p)) - p).norm() < 1e-15);
        let m = Motion {
            w: Vec3::new(0.3, -1.0, 2.0),
            v: Vec3::new(-0.7, 0.1, 0.4),
        };
        let back = x.inv_act_motion(&x.act_motion(&m));
        assert!((back.w - m.w).norm() < 1e-15 && (back.v - m.v).norm() < 1e-15);
        // Power is frame-invariant: <X m, X* f> = <m, f>.
        let f = Force {
            n: Vec3::new(1.0, 2.0, 3.0),
            f: Vec3::new(-3.0, 0.5, 0.25),
        };
        assert!((x.act_motion(&m).dot(&x.act_force(&f)) - m.dot(&f)).abs() < 1e-14);
    }

    #[test]
    fn an_inertia_moved_to_another_frame_gives_the_same_momentum() {
        let y = Inertia::from_com(
            2.5,
            &Vec3::new(0.1, -0.2, 0.3),
            &Mat3::new(0.3, 0.01, -0.02, 0.01, 0.2, 0.03, -0.02, 0.03, 0.25),
        );
        let x = transform();
        let m = Motion {
            w: Vec3::new(0.3, -1.0, 2.0),
            v: Vec3::new(-0.7, 0.1, 0.4),
        };
        let direct = x.act_force(&y.mul_motion(&m));
        let moved = x.act_inertia(&y).mul_motion(&x.act_motion(&m));
        assert!((direct.n - moved.n).norm() < 1e-14 && (direct.f - moved.f).norm() < 1e-14);
        assert!(
            (y.inertia_about_com()
                - Mat3::new(0.3, 0.01, -0.02, 0.01, 0.2, 0.03, -0.02, 0.03, 0.25))
            .abs()
            .max()
                < 1e-15
        );
        // Kinetic energy 1/2 v^T I v by hand for a point mass at c: 1/2 m |v + w x c|^2.
        let pm = Inertia::from_com(2.0, &Vec3::new(0.5, 0.0, 0.0), &Mat3::zeros());
        let ke = 0.5 * m.dot(&pm.mul_motion(&m));
        let vc = m.v + m.w.cross(&Vec3::new(0.5, 0.0, 0.0));
        assert!((ke - vc.norm_squared()).abs() < 1e-14);
    }
}
