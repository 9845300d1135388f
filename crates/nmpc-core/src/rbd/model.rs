//! The kinematic tree as data (Pinocchio's `Model`): a parent index, a joint type, a
//! placement and a body inertia per moving joint, in fixed-capacity arrays; and its
//! construction from a [`RobotSpec`], which checks everything a file can get wrong and
//! names the link or joint at fault.

use thiserror::Error;

use super::spatial::{rotation_axis_angle, rotation_z_to, Inertia, Mat3, Transform, Vec3};
use super::spec::{InertialSpec, JointSpec, JointTypeSpec, LimitSpec, PoseSpec, RobotSpec};
use super::MAX_JOINTS;
use crate::model::GRAVITY_M_S2;

/// The motion of a moving joint, as the algorithms see it (a continuous joint is a
/// revolute one without position limits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum JointType {
    /// Rotation about the axis, within position limits.
    #[default]
    Revolute,
    /// Rotation about the axis, unbounded.
    Continuous,
    /// Translation along the axis.
    Prismatic,
}

impl JointType {
    /// URDF's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            Self::Revolute => "revolute",
            Self::Continuous => "continuous",
            Self::Prismatic => "prismatic",
        }
    }

    /// Whether the joint translates (its units are m, m/s and N, not rad, rad/s and N m).
    pub fn is_prismatic(self) -> bool {
        self == Self::Prismatic
    }
}

/// A joint's limits; `None` where the file gives none (or 0, URDF 1.0's value for an
/// attribute left out: a zero effort or velocity limit would make the joint useless).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Limits {
    /// Lower and upper position, rad or m (`None` for a continuous joint).
    pub position: Option<[f64; 2]>,
    /// Speed, rad/s or m/s.
    pub velocity: Option<f64>,
    /// Torque or force, N m or N.
    pub effort: Option<f64>,
}

/// What the tree knows of one moving joint beyond its dynamics: names, limits, what was
/// merged into its body. Not used by the algorithms.
#[derive(Debug, Clone, PartialEq)]
pub struct JointInfo {
    /// The joint's name.
    pub name: String,
    /// Its type.
    pub kind: JointType,
    /// The index of its parent joint, `None` when it hangs from the base.
    pub parent: Option<usize>,
    /// The link it hangs from.
    pub parent_link: String,
    /// The link it moves.
    pub child_link: String,
    /// Its unit axis in its own frame (the file's, normalised).
    pub axis: [f64; 3],
    /// Its limits.
    pub limits: Limits,
    /// Viscous damping, N m s/rad or N s/m (URDF `<dynamics damping>`; not in the rigid-body
    /// algorithms, which compute the rigid-body terms only, as Pinocchio's do).
    pub damping: f64,
    /// Coulomb friction, N m or N (URDF `<dynamics friction>`; likewise not in them).
    pub friction: f64,
    /// The links of its body: the child link, then those fixed to it (and locked joints'
    /// children), in the order they were merged.
    pub links: Vec<String>,
    /// The body's mass, kg.
    pub mass_kg: f64,
    /// The body's centre of mass in the joint's frame, m.
    pub com_m: [f64; 3],
}

/// Why a robot description was refused. Every variant names the link or joint at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// A floating, planar or spherical joint.
    #[error("joint `{joint}`: type `{kind}` is not supported (a fixed-base tree of revolute, continuous, prismatic and fixed joints)")]
    UnsupportedJoint {
        /// The joint.
        joint: String,
        /// Its type.
        kind: &'static str,
    },
    /// A joint that mimics another and is not locked.
    #[error("joint `{joint}` mimics `{mimic}`: mimic joints are not supported (lock it with `locked_joints`)")]
    Mimic {
        /// The joint.
        joint: String,
        /// The joint it follows.
        mimic: String,
    },
    /// Two links or two joints of one name.
    #[error("two {what}s named `{name}`")]
    Duplicate {
        /// `link` or `joint`.
        what: &'static str,
        /// The name.
        name: String,
    },
    /// A joint whose parent or child link does not exist.
    #[error("joint `{joint}`: its {role} link `{link}` does not exist")]
    UnknownLink {
        /// The joint.
        joint: String,
        /// `parent` or `child`.
        role: &'static str,
        /// The missing link.
        link: String,
    },
    /// A link that is the child of two joints (a closed loop, or two trees joined).
    #[error("link `{link}` has two parents: joints `{first}` and `{second}` (a closed loop; a tree has one)")]
    TwoParents {
        /// The link.
        link: String,
        /// The first joint that names it as its child.
        first: String,
        /// The second.
        second: String,
    },
    /// More than one link without a parent.
    #[error("more than one root: links {} have no parent joint (one tree with one base)", list(.roots))]
    SeveralRoots {
        /// The links without a parent.
        roots: Vec<String>,
    },
    /// Links that no path from the root reaches: a cycle of joints.
    #[error("closed loop: links {} are not reachable from the root (every link is some joint's child)", list(.links))]
    ClosedLoop {
        /// The links on or below the cycle.
        links: Vec<String>,
    },
    /// The body a joint moves has no mass.
    #[error("link `{link}`: no <inertial> (or a zero mass), yet it is the body moved by joint `{joint}`, which needs a positive mass")]
    MissingInertial {
        /// The link (the joint's child).
        link: String,
        /// The joint.
        joint: String,
    },
    /// A link's inertial is not that of a physical body.
    #[error("link `{link}`: non-physical inertial: {reason}")]
    NonPhysicalInertia {
        /// The link.
        link: String,
        /// What is wrong.
        reason: String,
    },
    /// A joint value (axis, origin, limit, damping) that cannot be.
    #[error("joint `{joint}`: {field} = {value}: {reason}")]
    BadJointValue {
        /// The joint.
        joint: String,
        /// The attribute, e.g. `axis`, `limit.velocity`.
        field: &'static str,
        /// Its value as read.
        value: String,
        /// What is wrong.
        reason: &'static str,
    },
    /// More moving joints than the arrays hold.
    #[error("joint `{joint}` is moving joint {count}: more than {MAX_JOINTS}, the capacity (lock some with `locked_joints`)")]
    TooManyJoints {
        /// The first joint beyond the capacity.
        joint: String,
        /// Its number (capacity + 1).
        count: usize,
    },
    /// No moving joint at all.
    #[error("no moving joint: nothing to control")]
    NoJoints,
    /// A locked joint that is not in the file, or is not a moving one.
    #[error("locked joint `{joint}`: {reason}")]
    BadLock {
        /// The name as given.
        joint: String,
        /// What is wrong.
        reason: String,
    },
    /// A tree of another number of joints than the code that uses it was built for.
    #[error("the model has {found} moving joints, the code using it {expected}")]
    WrongJointCount {
        /// What the code needs.
        expected: usize,
        /// What the model has.
        found: usize,
    },
}

fn list(names: &[String]) -> String {
    names
        .iter()
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The motion subspace of a joint in its internal frame (see [`Model`]): rotation about,
/// or translation along, z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) enum Motion1 {
    #[default]
    RotZ,
    TransZ,
}

/// A fixed-base kinematic tree of up to [`MAX_JOINTS`] moving joints (Pinocchio's `Model`):
/// data only; the algorithms are functions of it and a [`super::Data`].
///
/// Joints are numbered depth first from the root, a link's children in the order the file
/// gives their joints: a joint's parent always has a smaller index, which every algorithm
/// relies on. This is the order of every command's joint vectors.
///
/// Internally each body's frame is its joint's frame turned so that the joint's axis is z
/// (placements and inertias are stored in those frames): the joint transform is then a
/// rotation about, or a translation along, z whatever the file's axis, and its motion
/// subspace a unit vector, which makes every algorithm cheaper. Nothing outside this module
/// sees those frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// The robot's name.
    pub name: String,
    /// The base (root) link.
    pub base_link: String,
    /// Gravity in the base frame, m/s^2 (URDF has none: (0, 0, -9.81), as Pinocchio's).
    pub gravity: Vec3,
    /// The joints locked at a value (turned fixed before the tree was built).
    pub locked: Vec<(String, f64)>,
    pub(crate) n: usize,
    pub(crate) parents: [Option<usize>; MAX_JOINTS],
    pub(crate) motions: [Motion1; MAX_JOINTS],
    /// Placement of body i's frame at q_i = 0 in its parent body's frame (internal frames).
    pub(crate) placements: [Transform; MAX_JOINTS],
    /// Body i's inertia in its internal frame.
    pub(crate) inertias: [Inertia; MAX_JOINTS],
    joints: Vec<JointInfo>,
}

impl Model {
    /// The number of moving joints.
    pub fn nv(&self) -> usize {
        self.n
    }

    /// The moving joints, in the tree's order.
    pub fn joints(&self) -> &[JointInfo] {
        &self.joints
    }

    /// The index of a moving joint by name.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// The parent of joint `i`, `None` for a joint on the base.
    pub fn parent(&self, i: usize) -> Option<usize> {
        self.parents[i]
    }

    /// The moving bodies' total mass, kg.
    pub fn mass_kg(&self) -> f64 {
        self.joints.iter().map(|j| j.mass_kg).sum()
    }

    /// Checks `spec` and builds its tree, with the joints named in `locked` made fixed at
    /// the given value first (e.g. a gripper's fingers).
    pub fn build(spec: &RobotSpec, locked: &[(String, f64)]) -> Result<Model, ModelError> {
        let tree = Tree::new(spec, locked)?;
        let mut b = Builder::new(spec, locked);
        b.visit(&tree, tree.root, None, &Transform::identity())?;
        b.finish(&tree)
    }
}

/// The links and joints by index, checked to form one tree.
/// A map from names to their index, refusing a name given twice.
fn index_names<'a>(
    what: &'static str,
    names: impl Iterator<Item = &'a str>,
) -> Result<std::collections::HashMap<&'a str, usize>, ModelError> {
    let mut map = std::collections::HashMap::new();
    for (i, n) in names.enumerate() {
        if map.insert(n, i).is_some() {
            return Err(ModelError::Duplicate {
                what,
                name: n.to_string(),
            });
        }
    }
    Ok(map)
}

struct Tree {
    root: usize,
    /// For each link, the joints of which it is the parent, in file order.
    children: Vec<Vec<usize>>,
    /// For each joint, its child link.
    child: Vec<usize>,
}

impl Tree {
    fn new(spec: &RobotSpec, locked: &[(String, f64)]) -> Result<Tree, ModelError> {
        let links = index_names("link", spec.links.iter().map(|l| l.name.as_str()))?;
        let joints = index_names("joint", spec.joints.iter().map(|j| j.name.as_str()))?;
        check_locks(spec, locked, &joints)?;
        let mut children = vec![Vec::new(); spec.links.len()];
        let mut parent_joint: Vec<Option<usize>> = vec![None; spec.links.len()];
        let mut child = Vec::with_capacity(spec.joints.len());
        for (ji, j) in spec.joints.iter().enumerate() {
            check_joint_type(j, locked)?;
            let find = |role, link: &str| {
                links.get(link).copied().ok_or(ModelError::UnknownLink {
                    joint: j.name.clone(),
                    role,
                    link: link.to_string(),
                })
            };
            let (p, c) = (find("parent", &j.parent)?, find("child", &j.child)?);
            if let Some(first) = parent_joint[c] {
                return Err(ModelError::TwoParents {
                    link: j.child.clone(),
                    first: spec.joints[first].name.clone(),
                    second: j.name.clone(),
                });
            }
            parent_joint[c] = Some(ji);
            children[p].push(ji);
            child.push(c);
        }
        let roots: Vec<usize> = (0..spec.links.len())
            .filter(|&l| parent_joint[l].is_none())
            .collect();
        let root = match roots.as_slice() {
            [r] => *r,
            [] => {
                return Err(ModelError::ClosedLoop {
                    links: spec.links.iter().map(|l| l.name.clone()).collect(),
                })
            }
            _ => {
                return Err(ModelError::SeveralRoots {
                    roots: roots.iter().map(|&l| spec.links[l].name.clone()).collect(),
                })
            }
        };
        let tree = Tree {
            root,
            children,
            child,
        };
        tree.check_reachable(spec)?;
        Ok(tree)
    }

    /// With one root and one parent per link, a link the root does not reach is on (or
    /// below) a cycle.
    fn check_reachable(&self, spec: &RobotSpec) -> Result<(), ModelError> {
        let mut seen = vec![false; spec.links.len()];
        let mut stack = vec![self.root];
        while let Some(l) = stack.pop() {
            seen[l] = true;
            stack.extend(self.children[l].iter().map(|&j| self.child[j]));
        }
        let lost: Vec<String> = (0..spec.links.len())
            .filter(|&l| !seen[l])
            .map(|l| spec.links[l].name.clone())
            .collect();
        if lost.is_empty() {
            Ok(())
        } else {
            Err(ModelError::ClosedLoop { links: lost })
        }
    }
}

fn is_locked(locked: &[(String, f64)], name: &str) -> Option<f64> {
    locked.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
}

fn check_joint_type(j: &JointSpec, locked: &[(String, f64)]) -> Result<(), ModelError> {
    match j.kind {
        JointTypeSpec::Floating | JointTypeSpec::Planar | JointTypeSpec::Spherical => {
            return Err(ModelError::UnsupportedJoint {
                joint: j.name.clone(),
                kind: j.kind.name(),
            })
        }
        _ => {}
    }
    match (&j.mimic, is_locked(locked, &j.name)) {
        (Some(m), None) => Err(ModelError::Mimic {
            joint: j.name.clone(),
            mimic: m.clone(),
        }),
        _ => Ok(()),
    }
}

fn check_locks(
    spec: &RobotSpec,
    locked: &[(String, f64)],
    joints: &std::collections::HashMap<&str, usize>,
) -> Result<(), ModelError> {
    for (k, (name, value)) in locked.iter().enumerate() {
        let bad = |reason: String| ModelError::BadLock {
            joint: name.clone(),
            reason,
        };
        if locked[..k].iter().any(|(n, _)| n == name) {
            return Err(bad("locked twice".into()));
        }
        let Some(&ji) = joints.get(name.as_str()) else {
            return Err(bad("no joint of that name in the file".into()));
        };
        let j = &spec.joints[ji];
        if !matches!(
            j.kind,
            JointTypeSpec::Revolute | JointTypeSpec::Continuous | JointTypeSpec::Prismatic
        ) {
            return Err(bad(format!(
                "it is {}; only a revolute, continuous or prismatic joint can be locked",
                j.kind.name()
            )));
        }
        if !value.is_finite() {
            return Err(bad(format!("value {value} is not finite")));
        }
        if let (Some(l), false) = (j.limit, j.kind == JointTypeSpec::Continuous) {
            if has_position_limits(&l) && !(l.lower..=l.upper).contains(value) {
                return Err(bad(format!(
                    "value {value} is outside its limits [{}, {}]",
                    l.lower, l.upper
                )));
            }
        }
    }
    Ok(())
}

fn has_position_limits(l: &LimitSpec) -> bool {
    !(l.lower == 0.0 && l.upper == 0.0) && l.lower.is_finite() && l.upper.is_finite()
}

/// The tree being built: moving joints in visit order, each body's inertia in its joint's
/// (file) frame.
struct Builder<'a> {
    spec: &'a RobotSpec,
    locked: &'a [(String, f64)],
    joints: Vec<JointInfo>,
    /// Per moving joint: placement in the parent body's joint frame (file frames), unit
    /// axis, motion, inertia of its body.
    placements: Vec<Transform>,
    axes: Vec<Vec3>,
    motions: Vec<Motion1>,
    inertias: Vec<Inertia>,
}

impl<'a> Builder<'a> {
    fn new(spec: &'a RobotSpec, locked: &'a [(String, f64)]) -> Self {
        Self {
            spec,
            locked,
            joints: Vec::new(),
            placements: Vec::new(),
            axes: Vec::new(),
            motions: Vec::new(),
            inertias: Vec::new(),
        }
    }

    /// Visits link `link`, which belongs to the body of moving joint `body` (`None`: the
    /// base) at `body_x_link`, and everything below it, depth first: its inertia goes into
    /// that body, a fixed (or locked) child joint extends the body, a moving one starts a
    /// new body.
    fn visit(
        &mut self,
        tree: &Tree,
        link: usize,
        body: Option<usize>,
        body_x_link: &Transform,
    ) -> Result<(), ModelError> {
        let l = &self.spec.links[link];
        if let Some(y) = link_inertia(&l.name, l.inertial.as_ref())? {
            if let Some(b) = body {
                self.inertias[b] = self.inertias[b].add(&body_x_link.act_inertia(&y));
            }
        }
        for &ji in &tree.children[link] {
            let j = &self.spec.joints[ji];
            let origin = pose(&j.origin).ok_or_else(|| ModelError::BadJointValue {
                joint: j.name.clone(),
                field: "origin",
                value: format!("xyz {:?} rpy {:?}", j.origin.xyz, j.origin.rpy),
                reason: "not finite",
            })?;
            let x = body_x_link.compose(&origin);
            let child = tree.child[ji];
            if j.kind == JointTypeSpec::Fixed {
                self.extend(tree, body, child, &x)?;
                continue;
            }
            let axis = unit_axis(j)?;
            if let Some(value) = is_locked(self.locked, &j.name) {
                let x = x.compose(&joint_motion(j.kind, &axis, value));
                self.extend(tree, body, child, &x)?;
                continue;
            }
            let k = self.start_body(j, body, x, axis)?;
            self.visit(tree, child, Some(k), &Transform::identity())?;
        }
        Ok(())
    }

    /// `child` joins `body` at `x`; a link of the base is never moved and adds nothing.
    fn extend(
        &mut self,
        tree: &Tree,
        body: Option<usize>,
        child: usize,
        x: &Transform,
    ) -> Result<(), ModelError> {
        if let Some(b) = body {
            self.joints[b]
                .links
                .push(self.spec.links[child].name.clone());
        }
        self.visit(tree, child, body, x)
    }

    /// A new moving joint `j` hanging from `parent` at `placement`; returns its index.
    fn start_body(
        &mut self,
        j: &JointSpec,
        parent: Option<usize>,
        placement: Transform,
        axis: Vec3,
    ) -> Result<usize, ModelError> {
        let k = self.joints.len();
        if k == MAX_JOINTS {
            return Err(ModelError::TooManyJoints {
                joint: j.name.clone(),
                count: k + 1,
            });
        }
        let kind = match j.kind {
            JointTypeSpec::Revolute => JointType::Revolute,
            JointTypeSpec::Continuous => JointType::Continuous,
            _ => JointType::Prismatic,
        };
        self.joints.push(JointInfo {
            name: j.name.clone(),
            kind,
            parent,
            parent_link: j.parent.clone(),
            child_link: j.child.clone(),
            axis: axis.into(),
            limits: limits(j, kind)?,
            damping: nonnegative(j, "dynamics.damping", j.damping)?,
            friction: nonnegative(j, "dynamics.friction", j.friction)?,
            links: vec![j.child.clone()],
            mass_kg: 0.0,
            com_m: [0.0; 3],
        });
        self.placements.push(placement);
        self.axes.push(axis);
        self.motions.push(if kind.is_prismatic() {
            Motion1::TransZ
        } else {
            Motion1::RotZ
        });
        self.inertias.push(Inertia::zero());
        Ok(k)
    }

    /// Checks every body's mass and moves placements and inertias into the internal frames
    /// (each joint's axis along z).
    fn finish(mut self, tree: &Tree) -> Result<Model, ModelError> {
        let n = self.joints.len();
        if n == 0 {
            return Err(ModelError::NoJoints);
        }
        let mut model = Model {
            name: self.spec.name.clone(),
            base_link: self.spec.links[tree.root].name.clone(),
            gravity: Vec3::new(0.0, 0.0, -GRAVITY_M_S2),
            locked: self.locked.to_vec(),
            n,
            parents: [None; MAX_JOINTS],
            motions: [Motion1::RotZ; MAX_JOINTS],
            placements: [Transform::identity(); MAX_JOINTS],
            inertias: [Inertia::zero(); MAX_JOINTS],
            joints: Vec::new(),
        };
        let frames: Vec<Mat3> = self.axes.iter().map(rotation_z_to).collect();
        for (i, info) in self.joints.iter_mut().enumerate() {
            let y = &self.inertias[i];
            if y.m <= 0.0 {
                return Err(ModelError::MissingInertial {
                    link: info.child_link.clone(),
                    joint: info.name.clone(),
                });
            }
            info.mass_kg = y.m;
            info.com_m = y.com().into();
            let parent_frame = info.parent.map_or(Mat3::identity(), |p| frames[p]);
            let to_parent = Transform::rotation(parent_frame.transpose());
            let from_own = Transform::rotation(frames[i]);
            model.placements[i] = to_parent.compose(&self.placements[i]).compose(&from_own);
            model.inertias[i] = Transform::rotation(frames[i].transpose()).act_inertia(y);
            model.parents[i] = info.parent;
            model.motions[i] = self.motions[i];
        }
        model.joints = self.joints;
        Ok(model)
    }
}

/// The joint's axis, normalised; a zero or non-finite axis is refused.
fn unit_axis(j: &JointSpec) -> Result<Vec3, ModelError> {
    let a = Vec3::from(j.axis);
    let norm = a.norm();
    if !(norm.is_finite() && norm > 1e-9) {
        return Err(ModelError::BadJointValue {
            joint: j.name.clone(),
            field: "axis",
            value: format!("{:?}", j.axis),
            reason: "not a direction (zero or not finite)",
        });
    }
    Ok(a / norm)
}

fn nonnegative(j: &JointSpec, field: &'static str, v: f64) -> Result<f64, ModelError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(ModelError::BadJointValue {
            joint: j.name.clone(),
            field,
            value: v.to_string(),
            reason: "must be finite and >= 0",
        })
    }
}

/// The joint's limits: a zero effort or velocity is URDF 1.0's value for one left out, and
/// so is a position range of [0, 0]; infinity (URDF 1.2's) is no limit.
fn limits(j: &JointSpec, kind: JointType) -> Result<Limits, ModelError> {
    let Some(l) = j.limit else {
        return Ok(Limits::default());
    };
    let bad = |field, v: f64, reason| ModelError::BadJointValue {
        joint: j.name.clone(),
        field,
        value: v.to_string(),
        reason,
    };
    let positive = |field, v: f64| -> Result<Option<f64>, ModelError> {
        if v.is_nan() || v < 0.0 {
            Err(bad(field, v, "must be >= 0"))
        } else {
            Ok((v > 0.0 && v.is_finite()).then_some(v))
        }
    };
    let position = if kind == JointType::Continuous || !has_position_limits(&l) {
        None
    } else if l.lower > l.upper {
        return Err(bad("limit.lower", l.lower, "above limit.upper"));
    } else {
        Some([l.lower, l.upper])
    };
    Ok(Limits {
        position,
        velocity: positive("limit.velocity", l.velocity)?,
        effort: positive("limit.effort", l.effort)?,
    })
}

/// Reads a pose, refusing what is not finite.
fn pose(p: &PoseSpec) -> Option<Transform> {
    (p.xyz.iter().chain(&p.rpy).all(|v| v.is_finite()))
        .then(|| Transform::from_xyz_rpy(&p.xyz, &p.rpy))
}

/// A link's inertial in the link's frame, checked physical; `None` for a massless frame
/// (no inertial, or mass and inertia all zero).
pub(crate) fn link_inertia(
    link: &str,
    inertial: Option<&InertialSpec>,
) -> Result<Option<Inertia>, ModelError> {
    let Some(s) = inertial else {
        return Ok(None);
    };
    let bad = |reason: String| ModelError::NonPhysicalInertia {
        link: link.to_string(),
        reason,
    };
    let [ixx, ixy, ixz, iyy, iyz, izz] = s.inertia;
    let values = std::iter::once(s.mass).chain(s.inertia);
    if !values.clone().all(f64::is_finite) {
        return Err(bad("a value is not finite".into()));
    }
    if s.mass < 0.0 || (s.mass == 0.0 && s.inertia.iter().any(|&v| v != 0.0)) {
        return Err(bad(format!("mass {} kg <= 0", s.mass)));
    }
    if s.mass == 0.0 {
        return Ok(None);
    }
    let i = Mat3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz);
    let mut ev: Vec<f64> = i.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    let tol = 1e-12 * ev[2].abs().max(f64::MIN_POSITIVE);
    if ev[0] <= 0.0 {
        return Err(bad(format!(
            "inertia tensor not positive definite (principal moments {:e}, {:e}, {:e} kg m^2)",
            ev[0], ev[1], ev[2]
        )));
    }
    if ev[0] + ev[1] < ev[2] - tol {
        return Err(bad(format!(
            "triangle inequality broken: principal moments {:e} + {:e} < {:e} kg m^2",
            ev[0], ev[1], ev[2]
        )));
    }
    let Some(frame) = pose(&s.origin) else {
        return Err(bad("its origin is not finite".into()));
    };
    let i_link = frame.rot * i * frame.rot.transpose();
    Ok(Some(Inertia::from_com(s.mass, &frame.trans, &i_link)))
}

/// The motion of a joint at `value` in its own frame.
fn joint_motion(kind: JointTypeSpec, axis: &Vec3, value: f64) -> Transform {
    match kind {
        JointTypeSpec::Prismatic => Transform {
            rot: Mat3::identity(),
            trans: axis * value,
        },
        _ => Transform::rotation(rotation_axis_angle(axis, value)),
    }
}
