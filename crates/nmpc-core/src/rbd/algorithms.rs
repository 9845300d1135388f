//! The dynamics algorithms over a [`Model`] and a preallocated [`Data`] (Pinocchio's
//! pattern): RNEA, CRBA, gravity, Coriolis, forward dynamics (CRBA + Cholesky, and ABA), the
//! Coriolis matrix, the potential energy. None allocates: every array is in `Data`, of the
//! fixed capacity [`MAX_JOINTS`], of which the first `model.nv()` entries are used.

// The algorithms walk parallel per-joint arrays (the model's, the data's, the caller's
// slices) by joint index, as the textbooks write them; iterators over one of them would
// hide that.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Matrix6, SMatrix, SVector, Vector6};

use super::model::{Model, Motion1};
use super::spatial::{skew, Force, Inertia, Motion, Transform, Vec3};
use super::MAX_JOINTS;

/// A joint-space vector of the capacity (entries past `nv` are 0).
pub type JointVector = SVector<f64, MAX_JOINTS>;
/// A joint-space matrix of the capacity (entries past `nv` are 0).
pub type JointMatrix = SMatrix<f64, MAX_JOINTS, MAX_JOINTS>;

const ZEROS: [f64; MAX_JOINTS] = [0.0; MAX_JOINTS];

/// The work space and results of the algorithms for one model (Pinocchio's `Data`): made
/// once, outside the loop, and reused by every call.
#[derive(Debug, Clone)]
pub struct Data {
    n: usize,
    /// Placement of body i in its parent body's frame at the last q.
    li_x_i: [Transform; MAX_JOINTS],
    /// Placement of body i in the base frame at the last q (where an algorithm needs it).
    o_x_i: [Transform; MAX_JOINTS],
    v: [Motion; MAX_JOINTS],
    a: [Motion; MAX_JOINTS],
    f: [Force; MAX_JOINTS],
    ycrb: [Inertia; MAX_JOINTS],
    /// ABA's articulated inertias and bias forces, and the ones handed to the parent.
    ia: [Matrix6<f64>; MAX_JOINTS],
    pa: [Vector6<f64>; MAX_JOINTS],
    /// The Coriolis matrix's world-frame terms per body.
    s_o: [Vector6<f64>; MAX_JOINTS],
    sdot_o: [Vector6<f64>; MAX_JOINTS],
    b_o: [Matrix6<f64>; MAX_JOINTS],
    i_o: [Matrix6<f64>; MAX_JOINTS],
    /// The joint torques of the last RNEA (or bias of the last forward dynamics), N m / N.
    pub tau: JointVector,
    /// The inertia matrix M(q) of the last CRBA (both triangles).
    pub m: JointMatrix,
    /// The Cholesky factor L of M (lower triangle) of the last forward dynamics.
    pub l: JointMatrix,
    /// The accelerations of the last forward dynamics.
    pub qdd: JointVector,
    /// The gravity torques g(q) of the last [`gravity`].
    pub g: JointVector,
    /// C(q, qd) qd of the last [`coriolis`].
    pub c_qd: JointVector,
    /// The Coriolis matrix C(q, qd) of the last [`coriolis_matrix`].
    pub c: JointMatrix,
}

impl Data {
    /// The work space for `model`.
    pub fn new(model: &Model) -> Self {
        Self {
            n: model.nv(),
            li_x_i: [Transform::identity(); MAX_JOINTS],
            o_x_i: [Transform::identity(); MAX_JOINTS],
            v: [Motion::zero(); MAX_JOINTS],
            a: [Motion::zero(); MAX_JOINTS],
            f: [Force::zero(); MAX_JOINTS],
            ycrb: [Inertia::zero(); MAX_JOINTS],
            ia: [Matrix6::zeros(); MAX_JOINTS],
            pa: [Vector6::zeros(); MAX_JOINTS],
            s_o: [Vector6::zeros(); MAX_JOINTS],
            sdot_o: [Vector6::zeros(); MAX_JOINTS],
            b_o: [Matrix6::zeros(); MAX_JOINTS],
            i_o: [Matrix6::zeros(); MAX_JOINTS],
            tau: JointVector::zeros(),
            m: JointMatrix::zeros(),
            l: JointMatrix::zeros(),
            qdd: JointVector::zeros(),
            g: JointVector::zeros(),
            c_qd: JointVector::zeros(),
            c: JointMatrix::zeros(),
        }
    }
}

/// The joint's motion subspace in its body frame, scaled by `x`.
#[inline]
fn s_times(m: Motion1, x: f64) -> Motion {
    match m {
        Motion1::RotZ => Motion {
            w: Vec3::new(0.0, 0.0, x),
            v: Vec3::zeros(),
        },
        Motion1::TransZ => Motion {
            w: Vec3::zeros(),
            v: Vec3::new(0.0, 0.0, x),
        },
    }
}

/// `S^T f`: the joint's share of a force on its body.
#[inline]
fn s_dot(m: Motion1, f: &Force) -> f64 {
    match m {
        Motion1::RotZ => f.n.z,
        Motion1::TransZ => f.f.z,
    }
}

fn check(model: &Model, data: &Data, v: &[f64]) {
    assert!(
        data.n == model.nv() && v.len() == model.nv(),
        "a vector of {} for a model of {} joints (data made for {})",
        v.len(),
        model.nv(),
        data.n
    );
}

/// The placements of every body in its parent's frame at `q`.
#[inline]
fn placements(model: &Model, data: &mut Data, q: &[f64]) {
    for i in 0..model.n {
        let p = &model.placements[i];
        data.li_x_i[i] = match model.motions[i] {
            Motion1::RotZ => {
                let (s, c) = q[i].sin_cos();
                let (c0, c1) = (p.rot.column(0), p.rot.column(1));
                let mut rot = p.rot;
                rot.set_column(0, &(c0 * c + c1 * s));
                rot.set_column(1, &(c1 * c - c0 * s));
                Transform {
                    rot,
                    trans: p.trans,
                }
            }
            Motion1::TransZ => Transform {
                rot: p.rot,
                trans: p.trans + p.rot.column(2) * q[i],
            },
        };
    }
}

/// RNEA on placements already computed, with base acceleration `a0` (minus gravity, or
/// zero): writes `data.tau`.
fn rnea_pass(model: &Model, data: &mut Data, qd: &[f64], qdd: &[f64], a0: &Motion) {
    for i in 0..model.n {
        let x = &data.li_x_i[i];
        let vj = s_times(model.motions[i], qd[i]);
        let (vp, ap) = match model.parents[i] {
            Some(p) => (x.inv_act_motion(&data.v[p]), x.inv_act_motion(&data.a[p])),
            None => (Motion::zero(), x.inv_act_motion(a0)),
        };
        let v = vp.add(&vj);
        let a = ap
            .add(&s_times(model.motions[i], qdd[i]))
            .add(&v.cross_motion(&vj));
        let y = &model.inertias[i];
        data.f[i] = y.mul_motion(&a).add(&v.cross_force(&y.mul_motion(&v)));
        data.v[i] = v;
        data.a[i] = a;
    }
    for i in (0..model.n).rev() {
        data.tau[i] = s_dot(model.motions[i], &data.f[i]);
        if let Some(p) = model.parents[i] {
            let fp = data.li_x_i[i].act_force(&data.f[i]);
            data.f[p] = data.f[p].add(&fp);
        }
    }
}

fn minus_gravity(model: &Model) -> Motion {
    Motion {
        w: Vec3::zeros(),
        v: -model.gravity,
    }
}

/// Inverse dynamics (RNEA): tau = M(q) qdd + C(q, qd) qd + g(q), rigid-body terms only
/// (the joints' damping and friction are the caller's). Returns `data.tau[..n]`.
pub fn rnea<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
) -> &'d [f64] {
    check(model, data, q);
    check(model, data, qd);
    check(model, data, qdd);
    placements(model, data, q);
    rnea_pass(model, data, qd, qdd, &minus_gravity(model));
    &data.tau.as_slice()[..model.n]
}

/// The gravity torques g(q) (RNEA at rest). Returns `data.g[..n]`.
pub fn gravity<'d>(model: &Model, data: &'d mut Data, q: &[f64]) -> &'d [f64] {
    check(model, data, q);
    let n = model.n;
    placements(model, data, q);
    rnea_pass(model, data, &ZEROS[..n], &ZEROS[..n], &minus_gravity(model));
    data.g = data.tau;
    &data.g.as_slice()[..n]
}

/// The Coriolis and centripetal torques C(q, qd) qd (RNEA without gravity and with
/// qdd = 0). Returns `data.c_qd[..n]`.
pub fn coriolis<'d>(model: &Model, data: &'d mut Data, q: &[f64], qd: &[f64]) -> &'d [f64] {
    check(model, data, q);
    check(model, data, qd);
    let n = model.n;
    placements(model, data, q);
    rnea_pass(model, data, qd, &ZEROS[..n], &Motion::zero());
    data.c_qd = data.tau;
    &data.c_qd.as_slice()[..n]
}

/// CRBA on placements already computed: writes `data.m` (both triangles).
fn crba_pass(model: &Model, data: &mut Data) {
    let n = model.n;
    data.ycrb[..n].copy_from_slice(&model.inertias[..n]);
    for i in (0..n).rev() {
        let mi = model.motions[i];
        let mut f = data.ycrb[i].mul_motion(&s_times(mi, 1.0));
        data.m[(i, i)] = s_dot(mi, &f);
        let mut j = i;
        while let Some(p) = model.parents[j] {
            f = data.li_x_i[j].act_force(&f);
            j = p;
            let mij = s_dot(model.motions[j], &f);
            data.m[(i, j)] = mij;
            data.m[(j, i)] = mij;
        }
        if let Some(p) = model.parents[i] {
            let y = data.li_x_i[i].act_inertia(&data.ycrb[i]);
            data.ycrb[p] = data.ycrb[p].add(&y);
        }
    }
}

/// The joint-space inertia matrix M(q) (CRBA), into `data.m` (both triangles; entries of
/// joints on different branches are 0).
pub fn crba(model: &Model, data: &mut Data, q: &[f64]) {
    check(model, data, q);
    placements(model, data, q);
    crba_pass(model, data);
}

/// Cholesky factorisation of `data.m`'s n x n block into `data.l`; false if M is not
/// positive definite (or not finite).
fn cholesky(n: usize, data: &mut Data) -> bool {
    for j in 0..n {
        let mut d = data.m[(j, j)];
        for k in 0..j {
            d -= data.l[(j, k)] * data.l[(j, k)];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        data.l[(j, j)] = d;
        for i in j + 1..n {
            let mut s = data.m[(i, j)];
            for k in 0..j {
                s -= data.l[(i, k)] * data.l[(j, k)];
            }
            data.l[(i, j)] = s / d;
        }
    }
    true
}

/// Solves `L L^T x = b` in place in `data.qdd` (which holds b).
fn cholesky_solve(n: usize, data: &mut Data) {
    let (l, x) = (&data.l, &mut data.qdd);
    for i in 0..n {
        let mut s = x[i];
        for k in 0..i {
            s -= l[(i, k)] * x[k];
        }
        x[i] = s / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = x[i];
        for k in i + 1..n {
            s -= l[(k, i)] * x[k];
        }
        x[i] = s / l[(i, i)];
    }
}

/// Forward dynamics by CRBA and a Cholesky factorisation of M:
/// qdd = M(q)^-1 (tau - C(q, qd) qd - g(q)). Leaves M in `data.m`, its factor in `data.l`,
/// the bias C qd + g in `data.tau`. Returns `data.qdd[..n]`, or `None` where M is not
/// positive definite (a non-finite state; never for a model that was built).
pub fn forward_dynamics<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
) -> Option<&'d [f64]> {
    check(model, data, q);
    check(model, data, qd);
    check(model, data, tau);
    let n = model.n;
    placements(model, data, q);
    rnea_pass(model, data, qd, &ZEROS[..n], &minus_gravity(model));
    crba_pass(model, data);
    if !cholesky(n, data) {
        return None;
    }
    for i in 0..n {
        data.qdd[i] = tau[i] - data.tau[i];
    }
    cholesky_solve(n, data);
    Some(&data.qdd.as_slice()[..n])
}

/// Solves M(q) x = b by CRBA and a Cholesky factorisation (the D0(q^)^-1 of the
/// estimator (35)). Leaves M in `data.m`, its factor in `data.l`; returns `data.qdd[..n]`
/// holding x, or `None` where M is not positive definite (a non-finite state).
pub fn inertia_solve<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    b: &[f64],
) -> Option<&'d [f64]> {
    check(model, data, q);
    check(model, data, b);
    let n = model.n;
    placements(model, data, q);
    crba_pass(model, data);
    if !cholesky(n, data) {
        return None;
    }
    data.qdd.as_mut_slice()[..n].copy_from_slice(b);
    cholesky_solve(n, data);
    Some(&data.qdd.as_slice()[..n])
}

/// A spatial inertia as a 6x6 matrix over (angular; linear).
fn inertia6(y: &Inertia) -> Matrix6<f64> {
    let sh = skew(&y.h);
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&y.i);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&sh);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sh));
    m.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(nalgebra::Matrix3::identity() * y.m));
    m
}

fn m6(m: &Motion) -> Vector6<f64> {
    Vector6::new(m.w.x, m.w.y, m.w.z, m.v.x, m.v.y, m.v.z)
}

/// The 6x6 matrix of a transform acting on force vectors (child to parent),
/// `X* = [[R, [p]x R], [0, R]]`.
fn x_force(x: &Transform) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&x.rot);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&x.rot);
    m.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(skew(&x.trans) * x.rot));
    m
}

/// Forward dynamics by the articulated-body algorithm (ABA), O(n): the same result as
/// [`forward_dynamics`] by another route (each checks the other in the tests). Returns
/// `data.qdd[..n]`, or `None` where an articulated inertia is not positive (a non-finite
/// state).
pub fn aba<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
) -> Option<&'d [f64]> {
    check(model, data, q);
    check(model, data, qd);
    check(model, data, tau);
    let n = model.n;
    placements(model, data, q);
    // Pass 1: velocities, velocity-product accelerations c_i (in data.a), bias forces.
    for i in 0..n {
        let x = &data.li_x_i[i];
        let vj = s_times(model.motions[i], qd[i]);
        let vp = model.parents[i].map_or(Motion::zero(), |p| x.inv_act_motion(&data.v[p]));
        let v = vp.add(&vj);
        data.a[i] = v.cross_motion(&vj);
        let y = &model.inertias[i];
        data.ia[i] = inertia6(y);
        data.pa[i] = {
            let f = v.cross_force(&y.mul_motion(&v));
            Vector6::new(f.n.x, f.n.y, f.n.z, f.f.x, f.f.y, f.f.z)
        };
        data.v[i] = v;
    }
    // Pass 2: articulated inertias, from the leaves (the joint's row and column of I^A are
    // its S: index 2 for a rotation about z, 5 for a translation along z).
    for i in (0..n).rev() {
        let k = if model.motions[i] == Motion1::RotZ {
            2
        } else {
            5
        };
        let u_vec = data.ia[i].column(k).into_owned();
        let d = u_vec[k];
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        let u = tau[i] - data.pa[i][k];
        data.qdd[i] = u; // u_i, kept until pass 3
        data.s_o[i] = u_vec; // U_i, kept until pass 3
        if let Some(p) = model.parents[i] {
            let ia = data.ia[i] - u_vec * u_vec.transpose() / d;
            let pa = data.pa[i] + ia * m6(&data.a[i]) + u_vec * (u / d);
            // Forces go to the parent by X*, inertias as X* I X^-1 = X* I X*^T.
            let xf = x_force(&data.li_x_i[i]);
            data.ia[p] += xf * ia * xf.transpose();
            data.pa[p] += xf * pa;
        }
    }
    // Pass 3: accelerations, from the root.
    let a0 = minus_gravity(model);
    for i in 0..n {
        let k = if model.motions[i] == Motion1::RotZ {
            2
        } else {
            5
        };
        let x = &data.li_x_i[i];
        let ap = match model.parents[i] {
            Some(p) => x.inv_act_motion(&data.a[p]),
            None => x.inv_act_motion(&a0),
        };
        let ap = ap.add(&data.a[i]);
        let apv = m6(&ap);
        let qdd = (data.qdd[i] - data.s_o[i].dot(&apv)) / data.ia[i][(k, k)];
        data.qdd[i] = qdd;
        data.a[i] = ap.add(&s_times(model.motions[i], qdd));
    }
    Some(&data.qdd.as_slice()[..n])
}

/// The base-frame placement of every body at `q` (after `placements`).
fn world_placements(model: &Model, data: &mut Data) {
    for i in 0..model.n {
        data.o_x_i[i] = match model.parents[i] {
            Some(p) => data.o_x_i[p].compose(&data.li_x_i[i]),
            None => data.li_x_i[i],
        };
    }
}

/// `(f x-bar*)`: the matrix with `(f x-bar*) v = v x* f`.
fn force_cross_bar(f: &Vector6<f64>) -> Matrix6<f64> {
    let n = Vec3::new(f[0], f[1], f[2]);
    let fl = Vec3::new(f[3], f[4], f[5]);
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&n)));
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&fl)));
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-skew(&fl)));
    m
}

/// `(v x)`, the motion cross-product matrix, and `(v x*) = -(v x)^T`.
fn motion_cross(v: &Motion) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    let (sw, sv) = (skew(&v.w), skew(&v.v));
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&sw);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&sw);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&sv);
    m
}

/// The Coriolis matrix C(q, qd) with `C qd` = [`coriolis`] and `dM/dt - 2 C` skew-symmetric
/// (the factorisation the passivity-based proofs use): C = sum over bodies of
/// `J^T (I dJ/dt + B(I, v) J)` in the base frame, with the body-level
/// `B = 1/2 ((v x*) I + (I v) x-bar* - I (v x))` (Echeandia & Wensing 2021; the algorithm of
/// Pinocchio's `computeCoriolisMatrix`), summed over subtrees so that it costs O(n^2).
/// Into `data.c`.
pub fn coriolis_matrix(model: &Model, data: &mut Data, q: &[f64], qd: &[f64]) {
    check(model, data, q);
    check(model, data, qd);
    let n = model.n;
    placements(model, data, q);
    world_placements(model, data);
    for i in 0..n {
        let ox = data.o_x_i[i];
        let s = ox.act_motion(&s_times(model.motions[i], 1.0));
        let vp = model.parents[i].map_or(Motion::zero(), |p| data.v[p]);
        let v = vp.add(&s.scale(qd[i])); // body i's twist, base frame
        data.v[i] = v;
        data.s_o[i] = m6(&s);
        data.sdot_o[i] = m6(&v.cross_motion(&s));
        let y = ox.act_inertia(&model.inertias[i]);
        let i6 = inertia6(&y);
        let vx = motion_cross(&v);
        let iv = i6 * m6(&v);
        data.b_o[i] = (-vx.transpose() * i6 + force_cross_bar(&iv) - i6 * vx) * 0.5;
        data.i_o[i] = i6;
    }
    // Subtree sums, leaves first.
    for i in (0..n).rev() {
        if let Some(p) = model.parents[i] {
            let (bi, ii) = (data.b_o[i], data.i_o[i]);
            data.b_o[p] += bi;
            data.i_o[p] += ii;
        }
    }
    data.c.fill(0.0);
    for j in 0..n {
        // k runs over j and its ancestors; subtree(j) is the deeper one's.
        let (ic, bc) = (data.i_o[j], data.b_o[j]);
        let sj = data.s_o[j];
        let col_j = ic * data.sdot_o[j] + bc * sj;
        let mut k = Some(j);
        while let Some(kk) = k {
            let sk = data.s_o[kk];
            data.c[(j, kk)] = sj.dot(&(ic * data.sdot_o[kk] + bc * sk));
            if kk != j {
                data.c[(kk, j)] = sk.dot(&col_j);
            }
            k = model.parents[kk];
        }
    }
}

/// The potential energy of gravity at `q`, J (zero with every body's centre of mass at the
/// base origin), with g(q) = dV/dq.
pub fn potential_energy(model: &Model, data: &mut Data, q: &[f64]) -> f64 {
    check(model, data, q);
    placements(model, data, q);
    world_placements(model, data);
    (0..model.n)
        .map(|i| {
            let y = &model.inertias[i];
            -y.m * model.gravity.dot(&data.o_x_i[i].point(&y.com()))
        })
        .sum()
}
