//! The compiled arm: [`DOF`] moving bodies in a serial chain (the description's fixed joints merged
//! into the bodies they hang from), the body-mounted part (links fixed to the base), the tool frame,
//! joint limits and friction; and its kinematics: link poses, the tool Jacobian and J-dot q-dot.

use crate::description::{
    ArmDescription, Invalid, JointKind, Mount, RevoluteFigures, mirror_name, mirror_y, rpy_matrix,
};
use crate::{DOF, JointVector, TaskJacobian, TaskVector};
use nalgebra::{Matrix3, Vector3};

/// Mass properties of a rigid body in some frame: mass, CoM and inertia about the CoM.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody {
    pub mass_kg: f64,
    pub com_m: Vector3<f64>,
    pub inertia_com_kgm2: Matrix3<f64>,
}

impl RigidBody {
    pub const ZERO: RigidBody = RigidBody {
        mass_kg: 0.0,
        com_m: Vector3::new(0.0, 0.0, 0.0),
        inertia_com_kgm2: Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    };

    /// The same body expressed in a frame in which this body's frame has orientation `rot` and
    /// origin `pos`.
    pub fn transformed(&self, rot: &Matrix3<f64>, pos: &Vector3<f64>) -> RigidBody {
        RigidBody {
            mass_kg: self.mass_kg,
            com_m: pos + rot * self.com_m,
            inertia_com_kgm2: rot * self.inertia_com_kgm2 * rot.transpose(),
        }
    }

    /// The union of two bodies given in the same frame.
    pub fn combined(&self, other: &RigidBody) -> RigidBody {
        let m = self.mass_kg + other.mass_kg;
        if m <= 0.0 {
            return RigidBody::ZERO;
        }
        let c = (self.com_m * self.mass_kg + other.com_m * other.mass_kg) / m;
        let shift = |b: &RigidBody| {
            let d = b.com_m - c;
            b.inertia_com_kgm2
                + b.mass_kg * (Matrix3::identity() * d.norm_squared() - d * d.transpose())
        };
        RigidBody {
            mass_kg: m,
            com_m: c,
            inertia_com_kgm2: shift(self) + shift(other),
        }
    }
}

/// Position, velocity and torque limits per joint (URDF `<limit>`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub lower_rad: JointVector,
    pub upper_rad: JointVector,
    pub effort_nm: JointVector,
    pub velocity_radps: JointVector,
}

/// Joint friction: tau_f = viscous qd + coulomb tanh(qd / smoothing), the torque the joint loses
/// (it enters M qdd + h + tau_f = tau + J^T F_ext).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointFriction {
    pub viscous_nms_per_rad: JointVector,
    pub coulomb_nm: JointVector,
    pub smoothing_radps: f64,
}

impl JointFriction {
    pub fn none() -> Self {
        Self {
            viscous_nms_per_rad: JointVector::zeros(),
            coulomb_nm: JointVector::zeros(),
            smoothing_radps: 1.0,
        }
    }

    pub fn torque(&self, qd: &JointVector) -> JointVector {
        let mut t = JointVector::zeros();
        for i in 0..DOF {
            t[i] = self.viscous_nms_per_rad[i] * qd[i]
                + self.coulomb_nm[i] * (qd[i] / self.smoothing_radps).tanh();
        }
        t
    }
}

/// A joint at which a position lies outside the limits.
#[derive(Debug, Clone, PartialEq)]
pub struct LimitViolation {
    pub joint: usize,
    pub value_rad: f64,
    pub lower_rad: f64,
    pub upper_rad: f64,
}

/// One moving body: its joint (placement in the parent body's frame, axis in its own frame) and
/// its mass properties in its own frame (fixed children merged in).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Body {
    origin_rot: Matrix3<f64>,
    origin_pos_m: Vector3<f64>,
    axis: Vector3<f64>,
    inertia: RigidBody,
}

/// A 7-DoF arm on the base frame {A} (see the crate docs for the frames).
#[derive(Debug, Clone, PartialEq)]
pub struct ArmModel {
    bodies: [Body; DOF],
    /// Links fixed to the base (the URDF's RArm0), in {A}: they move with the body, add to the
    /// wrench on it, and take no joint torque.
    mounted: RigidBody,
    tool_rot: Matrix3<f64>,
    tool_pos_m: Vector3<f64>,
    pub limits: JointLimits,
    pub friction: JointFriction,
    joint_names: Vec<String>,
}

/// Rotation by `q` about the unit axis `a` (Rodrigues).
fn axis_rotation(a: &Vector3<f64>, q: f64) -> Matrix3<f64> {
    let (s, c) = q.sin_cos();
    let k = a.cross_matrix();
    Matrix3::identity() + k * s + k * k * (1.0 - c)
}

/// The rigid body of the named link (none described: a massless one).
fn link_body(d: &ArmDescription, name: &str) -> RigidBody {
    d.links
        .iter()
        .find(|l| l.name == name)
        .map(|l| RigidBody {
            mass_kg: l.mass_kg,
            com_m: Vector3::from(l.com_m),
            inertia_com_kgm2: l.inertia_kgm2.matrix(),
        })
        .unwrap_or(RigidBody::ZERO)
}

impl ArmModel {
    /// Builds the model of a checked description (`description.validate()` is run again here).
    pub fn new(d: &ArmDescription, mount: &Mount) -> Result<Self, Invalid> {
        let order = d.validate()?;
        let link = |name: &str| link_body(d, name);
        let mut bodies = [Body {
            origin_rot: Matrix3::identity(),
            origin_pos_m: Vector3::zeros(),
            axis: Vector3::z(),
            inertia: RigidBody::ZERO,
        }; DOF];
        let mut mounted = RigidBody::ZERO;
        let mut figures = [RevoluteFigures::default(); DOF];
        let mut joint_names = Vec::with_capacity(DOF);
        // Frame of the link last reached, in the frame of the current body (None: the base {A}).
        let mut acc_rot = Matrix3::identity();
        let mut acc_pos = Vector3::new(0.0, 0.0, mount.base_link_above_ball_centre_m);
        let mut current: Option<usize> = None;
        for &ji in &order {
            let j = &d.joints[ji];
            let r = rpy_matrix(j.rpy_rad);
            let p = Vector3::from(j.xyz_m);
            // Joint frame (before its rotation) in the current body's frame.
            let jrot = acc_rot * r;
            let jpos = acc_pos + acc_rot * p;
            match j.kind {
                JointKind::Fixed => {
                    acc_rot = jrot;
                    acc_pos = jpos;
                    let child = link(&j.child).transformed(&acc_rot, &acc_pos);
                    match current {
                        None => mounted = mounted.combined(&child),
                        Some(b) => bodies[b].inertia = bodies[b].inertia.combined(&child),
                    }
                }
                JointKind::Revolute => {
                    let b = current.map_or(0, |b| b + 1);
                    let f = j.revolute_figures(ji)?;
                    bodies[b] = Body {
                        origin_rot: jrot,
                        origin_pos_m: jpos,
                        axis: Vector3::from(j.axis).normalize(),
                        inertia: link(&j.child),
                    };
                    figures[b] = f;
                    joint_names.push(j.name.clone());
                    acc_rot = Matrix3::identity();
                    acc_pos = Vector3::zeros();
                    current = Some(b);
                }
            }
        }
        let per_joint =
            |figure: fn(&RevoluteFigures) -> f64| JointVector::from_fn(|b, _| figure(&figures[b]));
        Ok(Self {
            bodies,
            mounted,
            tool_rot: acc_rot,
            tool_pos_m: acc_pos,
            limits: JointLimits {
                lower_rad: per_joint(|f| f.lower_rad),
                upper_rad: per_joint(|f| f.upper_rad),
                effort_nm: per_joint(|f| f.effort_nm),
                velocity_radps: per_joint(|f| f.velocity_radps),
            },
            friction: JointFriction {
                viscous_nms_per_rad: per_joint(|f| f.damping_nms_per_rad),
                coulomb_nm: per_joint(|f| f.friction_nm),
                smoothing_radps: d.coulomb_smoothing_radps,
            },
            joint_names,
        })
    }

    /// The mirror image about the x-z plane of {A}, exactly (matrices conjugated by S =
    /// diag(1, -1, 1), axes -S a, CoMs S c, inertias S I S; see
    /// [`ArmDescription::mirrored`] for the same on the description, which goes through rpy angles
    /// and loses a few digits near their gimbal lock).
    pub fn mirrored(&self) -> ArmModel {
        let s = mirror_y();
        let body = |b: &RigidBody| RigidBody {
            mass_kg: b.mass_kg,
            com_m: s * b.com_m,
            inertia_com_kgm2: s * b.inertia_com_kgm2 * s,
        };
        let mut out = self.clone();
        for (o, b) in out.bodies.iter_mut().zip(&self.bodies) {
            *o = Body {
                origin_rot: s * b.origin_rot * s,
                origin_pos_m: s * b.origin_pos_m,
                axis: -(s * b.axis),
                inertia: body(&b.inertia),
            };
        }
        out.mounted = body(&self.mounted);
        out.tool_rot = s * self.tool_rot * s;
        out.tool_pos_m = s * self.tool_pos_m;
        out.joint_names = self.joint_names.iter().map(|n| mirror_name(n)).collect();
        out
    }

    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    /// Mass properties of moving body `i` in its own frame.
    pub fn body(&self, i: usize) -> &RigidBody {
        &self.bodies[i].inertia
    }

    /// Links fixed to the base, in {A}.
    pub fn mounted(&self) -> &RigidBody {
        &self.mounted
    }

    /// The shoulder: the first joint's origin in {A} (it does not move with the joints).
    pub fn shoulder_m(&self) -> Vector3<f64> {
        self.bodies[0].origin_pos_m
    }

    /// Mass of the moving bodies plus the mounted links.
    pub fn total_mass_kg(&self) -> f64 {
        self.mounted.mass_kg + self.bodies.iter().map(|b| b.inertia.mass_kg).sum::<f64>()
    }

    /// Scales every mass and inertia by `s` (a nominal model that misjudges the arm's mass).
    pub fn scale_mass(&mut self, s: f64) {
        for b in &mut self.bodies {
            b.inertia.mass_kg *= s;
            b.inertia.inertia_com_kgm2 *= s;
        }
        self.mounted.mass_kg *= s;
        self.mounted.inertia_com_kgm2 *= s;
    }

    /// Shifts the CoM of moving body `i` by `d_m` in its own frame (a nominal model error).
    pub fn shift_com(&mut self, i: usize, d_m: Vector3<f64>) {
        self.bodies[i].inertia.com_m += d_m;
    }

    /// Link frames, CoMs, inertias and the tool frame in {A} at the joint angles `q`.
    pub fn kinematics(&self, q: &JointVector) -> Kinematics {
        let mut k = Kinematics {
            rot: [Matrix3::identity(); DOF],
            pos_m: [Vector3::zeros(); DOF],
            axis: [Vector3::z(); DOF],
            com_m: [Vector3::zeros(); DOF],
            inertia_kgm2: [Matrix3::zeros(); DOF],
            mass_kg: [0.0; DOF],
            tool_rot: Matrix3::identity(),
            tool_pos_m: Vector3::zeros(),
        };
        let mut prot = Matrix3::identity();
        let mut ppos = Vector3::zeros();
        for (i, b) in self.bodies.iter().enumerate() {
            let jrot = prot * b.origin_rot;
            let rot = jrot * axis_rotation(&b.axis, q[i]);
            let pos = ppos + prot * b.origin_pos_m;
            k.rot[i] = rot;
            k.pos_m[i] = pos;
            k.axis[i] = jrot * b.axis;
            k.com_m[i] = pos + rot * b.inertia.com_m;
            k.inertia_kgm2[i] = rot * b.inertia.inertia_com_kgm2 * rot.transpose();
            k.mass_kg[i] = b.inertia.mass_kg;
            prot = rot;
            ppos = pos;
        }
        k.tool_rot = prot * self.tool_rot;
        k.tool_pos_m = ppos + prot * self.tool_pos_m;
        k
    }

    /// Whether `q` is within the position limits (the first joint outside them otherwise).
    pub fn check_limits(&self, q: &JointVector) -> Result<(), LimitViolation> {
        for i in 0..DOF {
            if !(q[i] >= self.limits.lower_rad[i] && q[i] <= self.limits.upper_rad[i]) {
                return Err(LimitViolation {
                    joint: i,
                    value_rad: q[i],
                    lower_rad: self.limits.lower_rad[i],
                    upper_rad: self.limits.upper_rad[i],
                });
            }
        }
        Ok(())
    }

    /// `tau` clamped to the effort limits, and which joints were clamped.
    pub fn clamp_torque(&self, tau: &JointVector) -> (JointVector, [bool; DOF]) {
        let mut out = *tau;
        let mut hit = [false; DOF];
        for i in 0..DOF {
            let e = self.limits.effort_nm[i];
            if out[i] > e || out[i] < -e {
                out[i] = out[i].clamp(-e, e);
                hit[i] = true;
            }
        }
        (out, hit)
    }

    /// The middle of each joint's range.
    pub fn mid_range(&self) -> JointVector {
        (self.limits.lower_rad + self.limits.upper_rad) * 0.5
    }

    /// Joint angles that put the tool point at `target_m` ({A}), by damped least squares from
    /// `q0`, within the joint limits; pulled towards `q0` in the null space. Returns the angles
    /// and the remaining position error (m).
    pub fn inverse_kinematics_position(
        &self,
        target_m: &Vector3<f64>,
        q0: &JointVector,
        iterations: usize,
    ) -> (JointVector, f64) {
        let mut q = *q0;
        for _ in 0..iterations {
            let k = self.kinematics(&q);
            let e = target_m - k.tool_pos_m;
            let err = e.norm();
            if err < 1e-10 {
                break;
            }
            let jv = k.tool_jacobian().fixed_rows::<3>(0).into_owned();
            let jjt = jv * jv.transpose();
            // Damped far from the target (large steps), exact near it (quadratic convergence).
            let lambda2 = 1e-3 * (err / 0.05).min(1.0);
            let (Some(damped), Some(exact)) = (
                (jjt + Matrix3::identity() * lambda2).try_inverse(),
                jjt.try_inverse(),
            ) else {
                break;
            };
            let null = crate::JointMatrix::identity() - jv.transpose() * exact * jv;
            let step = jv.transpose() * damped * e + null * (q0 - q) * 0.05;
            let n = step.norm();
            let step = if n > 0.2 { step * (0.2 / n) } else { step };
            q += step;
            for i in 0..DOF {
                q[i] = q[i].clamp(self.limits.lower_rad[i], self.limits.upper_rad[i]);
            }
        }
        let err = (target_m - self.kinematics(&q).tool_pos_m).norm();
        (q, err)
    }
}

/// Configuration-dependent quantities in {A}: what the Jacobian, the mass matrix and RNEA share.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    /// Orientation of link frame i in {A}.
    pub rot: [Matrix3<f64>; DOF],
    /// Origin of link frame i (on joint i's axis) in {A}.
    pub pos_m: [Vector3<f64>; DOF],
    /// Unit axis of joint i in {A}.
    pub axis: [Vector3<f64>; DOF],
    /// CoM of body i in {A}.
    pub com_m: [Vector3<f64>; DOF],
    /// Inertia of body i about its CoM, {A} axes.
    pub inertia_kgm2: [Matrix3<f64>; DOF],
    pub mass_kg: [f64; DOF],
    /// The tool frame (the hand point) in {A}.
    pub tool_rot: Matrix3<f64>,
    pub tool_pos_m: Vector3<f64>,
}

impl Kinematics {
    /// Geometric Jacobian of the tool point in {A}: rows [linear velocity; angular velocity] of the
    /// tool relative to the base, `[v; w] = J qd`.
    pub fn tool_jacobian(&self) -> TaskJacobian {
        let mut j = TaskJacobian::zeros();
        for i in 0..DOF {
            let z = self.axis[i];
            let v = z.cross(&(self.tool_pos_m - self.pos_m[i]));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// J-dot q-dot: the tool's acceleration [linear; angular] relative to the base at zero joint
    /// acceleration (the base held still), by the Newton-Euler forward recursion.
    pub fn tool_jdot_qdot(&self, qd: &JointVector) -> TaskVector {
        let mut w = Vector3::zeros();
        let mut wd = Vector3::zeros();
        let mut a = Vector3::zeros();
        let mut o = Vector3::zeros();
        for i in 0..DOF {
            let r = self.pos_m[i] - o;
            a += wd.cross(&r) + w.cross(&w.cross(&r));
            let s = self.axis[i] * qd[i];
            wd += w.cross(&s);
            w += s;
            o = self.pos_m[i];
        }
        let r = self.tool_pos_m - o;
        let at = a + wd.cross(&r) + w.cross(&w.cross(&r));
        TaskVector::new(at.x, at.y, at.z, wd.x, wd.y, wd.z)
    }
}
