//! The 3D scene of the QUBE for Foxglove's 3D panel: `foxglove.SceneUpdate` on `/scene` and
//! `foxglove.FrameTransforms` on `/tf`, built at the scene's rate from the last tick and the
//! active controller's [`Plan`].
//!
//! Frames: `world` (the QUBE's top face at z = 0, x forward, z up) -> `base` -> `arm` (rotated
//! by the measured theta about z, counter-clockwise seen from above) -> `pendulum` (at the arm
//! tip, rotated by the measured alpha about the arm's axis; alpha = 0 hangs down); the same
//! chain `arm_estimate` -> `pendulum_estimate` for the estimate.
//!
//! Entities: the body, the arm and the pendulum in the supervisor mode's colour (the QUBE's
//! LED colours), the estimate as a translucent ghost, the MPC's predicted pendulum-tip path with
//! a ghost at the end of the horizon, the reference's (the FHOCP swing-up's or the set-point's)
//! tip path with a ghost at the present sample, the arm reference theta_ref as a line, and the
//! mode as text.

use super::TickRecord;
use crate::control::Plan;
use crate::types::Mode;
use foxglove::messages::{
    line_primitive, Color, CubePrimitive, CylinderPrimitive, FrameTransform, FrameTransforms,
    LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, TextPrimitive, Timestamp,
    Vector3,
};
use nalgebra::{UnitQuaternion, Vector3 as V3};

/// The QUBE's dimensions the scene draws \[m\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneGeometry {
    /// Arm length (pivot to pendulum pivot).
    pub lr: f64,
    /// Pendulum length.
    pub lp: f64,
}

impl Default for SceneGeometry {
    /// The QUBE-Servo 2's (the default parameters' `Lr`, `Lp`).
    fn default() -> Self {
        Self::from_params(&qube_plant::Params::default())
    }
}

impl SceneGeometry {
    /// The arm and pendulum lengths of `p` \[m\].
    pub fn from_params(p: &qube_plant::Params) -> Self {
        Self { lr: p.Lr, lp: p.Lp }
    }
}

/// Height of the arm above the body's top face [m].
const HUB: f64 = 0.012;
/// Edge of the body cube [m].
const BODY: f64 = 0.102;

/// What the scene needs of the last tick.
#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    theta: f64,
    alpha: f64,
    est: [f64; 4],
    theta_ref: f64,
    mode: Mode,
}

/// Builds the scene messages; keeps the last tick.
pub struct SceneBuilder {
    g: SceneGeometry,
    last: Seen,
}

fn ts(t: f64) -> Timestamp {
    let t = if t.is_finite() && t > 0.0 { t } else { 0.0 };
    let ns = (t * 1e9).round() as u64;
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn v3(v: V3<f64>) -> Vector3 {
    Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn quat(q: UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn pose(p: V3<f64>, q: UnitQuaternion<f64>) -> Pose {
    Pose {
        position: Some(v3(p)),
        orientation: Some(quat(q)),
    }
}

fn rgba(c: [f32; 3], a: f64) -> Color {
    Color {
        r: c[0] as f64,
        g: c[1] as f64,
        b: c[2] as f64,
        a,
    }
}

fn rot_z(theta: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&V3::z_axis(), theta)
}

fn rot_x(alpha: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&V3::x_axis(), alpha)
}

/// A cylinder's axis is its z; this lays it along x (the arm).
fn along_x() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&V3::y_axis(), std::f64::consts::FRAC_PI_2)
}

impl SceneBuilder {
    /// A scene builder for the given geometry.
    pub fn new(g: SceneGeometry) -> Self {
        Self {
            g,
            last: Seen::default(),
        }
    }

    /// Note the tick (called for every tick record).
    pub fn observe(&mut self, x: &TickRecord) {
        self.last = Seen {
            theta: x.theta,
            alpha: x.alpha,
            est: x.est,
            theta_ref: x.theta_ref,
            mode: x.mode,
        };
    }

    /// The pendulum pivot (the arm tip) in `base` at arm angle `theta`.
    pub fn arm_tip(&self, theta: f64) -> V3<f64> {
        rot_z(theta) * V3::new(self.g.lr, 0.0, HUB)
    }

    /// The pendulum tip in `base` at `(theta, alpha)`.
    pub fn pendulum_tip(&self, theta: f64, alpha: f64) -> V3<f64> {
        self.arm_tip(theta) + rot_z(theta) * (rot_x(alpha) * V3::new(0.0, 0.0, -self.g.lp))
    }

    fn arm_cylinder(&self, p: V3<f64>, q: UnitQuaternion<f64>, c: Color) -> CylinderPrimitive {
        CylinderPrimitive {
            pose: Some(pose(p, q * along_x())),
            size: Some(Vector3 {
                x: 0.007,
                y: 0.007,
                z: self.g.lr,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(c),
        }
    }

    fn pendulum_cylinder(&self, p: V3<f64>, q: UnitQuaternion<f64>, c: Color) -> CylinderPrimitive {
        CylinderPrimitive {
            pose: Some(pose(p, q)),
            size: Some(Vector3 {
                x: 0.0095,
                y: 0.0095,
                z: self.g.lp,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(c),
        }
    }

    /// The arm and the pendulum at `(theta, alpha)` as primitives in `base` (the ghosts).
    fn ghost(&self, theta: f64, alpha: f64, c: Color) -> [CylinderPrimitive; 2] {
        let qa = rot_z(theta);
        let arm = self.arm_cylinder(qa * V3::new(self.g.lr / 2.0, 0.0, HUB), qa, c);
        let qp = qa * rot_x(alpha);
        let mid = self.arm_tip(theta) + qp * V3::new(0.0, 0.0, -self.g.lp / 2.0);
        [arm, self.pendulum_cylinder(mid, qp, c)]
    }

    fn strip(&self, pts: impl Iterator<Item = V3<f64>>, c: Color) -> LinePrimitive {
        LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            pose: Some(pose(V3::zeros(), UnitQuaternion::identity())),
            thickness: 3.0,
            scale_invariant: true,
            points: pts
                .map(|p| Point3 {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                })
                .collect(),
            color: Some(c),
            colors: vec![],
            indices: vec![],
        }
    }

    fn entity(&self, t: f64, frame: &str, id: &str) -> SceneEntity {
        SceneEntity {
            timestamp: Some(ts(t)),
            frame_id: frame.into(),
            id: id.into(),
            frame_locked: true,
            ..Default::default()
        }
    }

    /// The arm and the pendulum as entities in their frames `[arm, pendulum]` (ids = frames).
    fn in_frames(&self, t: f64, frames: [&str; 2], c: Color) -> [SceneEntity; 2] {
        let mut arm = self.entity(t, frames[0], frames[0]);
        arm.cylinders.push(self.arm_cylinder(
            V3::new(self.g.lr / 2.0, 0.0, HUB),
            UnitQuaternion::identity(),
            c,
        ));
        let mut pend = self.entity(t, frames[1], frames[1]);
        pend.cylinders.push(self.pendulum_cylinder(
            V3::new(0.0, 0.0, -self.g.lp / 2.0),
            UnitQuaternion::identity(),
            c,
        ));
        [arm, pend]
    }

    /// The scene at time `t` with the active controller's plan (`plan.n == 0`: none).
    pub fn scene(&self, t: f64, plan: &Plan) -> SceneUpdate {
        let s = self.last;
        let mode = rgba(crate::rt::led_for(s.mode), 1.0);
        let ghost = rgba([1.0, 1.0, 1.0], 0.3);
        let mut body = self.entity(t, "base", "body");
        body.cubes.push(CubePrimitive {
            pose: Some(pose(
                V3::new(0.0, 0.0, -BODY / 2.0),
                UnitQuaternion::identity(),
            )),
            size: Some(Vector3 {
                x: BODY,
                y: BODY,
                z: BODY,
            }),
            color: Some(rgba([0.15, 0.15, 0.17], 1.0)),
        });
        body.cylinders.push(CylinderPrimitive {
            pose: Some(pose(
                V3::new(0.0, 0.0, HUB / 2.0),
                UnitQuaternion::identity(),
            )),
            size: Some(Vector3 {
                x: 0.025,
                y: 0.025,
                z: HUB,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(rgba([0.6, 0.6, 0.6], 1.0)),
        });
        body.texts.push(TextPrimitive {
            pose: Some(pose(
                V3::new(0.0, 0.0, self.g.lp + 0.06),
                UnitQuaternion::identity(),
            )),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: Some(mode),
            text: format!("{}  t = {t:.2} s", s.mode.as_str()),
        });
        // the arm and the pendulum in their own frames (measured, and the estimate's ghost)
        let [arm, pend] = self.in_frames(t, ["arm", "pendulum"], mode);
        let [est_arm, est_pend] = self.in_frames(t, ["arm_estimate", "pendulum_estimate"], ghost);
        let mut theta_ref = self.entity(t, "base", "theta_ref");
        if s.theta_ref.is_finite() {
            theta_ref.lines.push(
                self.strip(
                    [0.0, 1.3 * self.g.lr]
                        .into_iter()
                        .map(|r| rot_z(s.theta_ref) * V3::new(r, 0.0, HUB)),
                    rgba([1.0, 0.85, 0.1], 0.9),
                ),
            );
        }
        let n = (plan.n as usize).min(plan.predicted.len());
        let mut pred = self.entity(t, "base", "prediction");
        let mut refe = self.entity(t, "base", "reference");
        if n > 0 {
            let tip = |p: &[f32; 2]| self.pendulum_tip(p[0] as f64, p[1] as f64);
            let blue = rgba([0.2, 0.55, 1.0], 0.9);
            pred.lines
                .push(self.strip(plan.predicted[..n].iter().map(tip), blue));
            let e = plan.predicted[n - 1];
            pred.cylinders.extend(self.ghost(
                e[0] as f64,
                e[1] as f64,
                rgba([0.2, 0.55, 1.0], 0.35),
            ));
            let orange = rgba([1.0, 0.55, 0.1], 0.9);
            refe.lines
                .push(self.strip(plan.reference[..n].iter().map(tip), orange));
            let r0 = plan.reference[0];
            refe.cylinders.extend(self.ghost(
                r0[0] as f64,
                r0[1] as f64,
                rgba([1.0, 0.55, 0.1], 0.35),
            ));
        }
        SceneUpdate {
            deletions: vec![],
            entities: vec![body, arm, pend, est_arm, est_pend, theta_ref, pred, refe],
        }
    }

    /// The frames at time `t`: measured and estimated arm and pendulum.
    pub fn transforms(&self, t: f64) -> FrameTransforms {
        let s = self.last;
        let tf = |parent: &str, child: &str, p: V3<f64>, q: UnitQuaternion<f64>| FrameTransform {
            timestamp: Some(ts(t)),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(v3(p)),
            rotation: Some(quat(q)),
        };
        let tip = V3::new(self.g.lr, 0.0, HUB);
        FrameTransforms {
            transforms: vec![
                tf("world", "base", V3::zeros(), UnitQuaternion::identity()),
                tf("base", "arm", V3::zeros(), rot_z(s.theta)),
                tf("arm", "pendulum", tip, rot_x(s.alpha)),
                tf("base", "arm_estimate", V3::zeros(), rot_z(s.est[0])),
                tf("arm_estimate", "pendulum_estimate", tip, rot_x(s.est[1])),
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn b() -> SceneBuilder {
        SceneBuilder::new(SceneGeometry { lr: 0.1, lp: 0.2 })
    }

    #[test]
    fn geometry_follows_the_conventions() {
        let s = b();
        let close = |a: V3<f64>, e: [f64; 3]| (a - V3::from(e)).norm() < 1e-12;
        // hanging, arm forward
        assert!(close(s.pendulum_tip(0.0, 0.0), [0.1, 0.0, HUB - 0.2]));
        // upright
        assert!(close(s.pendulum_tip(0.0, PI), [0.1, 0.0, HUB + 0.2]));
        // theta counter-clockwise seen from above: +90 deg puts the arm on +y
        assert!(close(s.arm_tip(FRAC_PI_2), [0.0, 0.1, HUB]));
        // alpha = +90 deg swings the bob sideways, counter-clockwise seen from the arm's end
        assert!(close(s.pendulum_tip(0.0, FRAC_PI_2), [0.1, 0.2, HUB]));
        // the transforms put the pendulum frame where the tip function says
        let mut sb = b();
        sb.last.theta = 0.3;
        sb.last.alpha = 2.0;
        let tf = sb.transforms(1.0);
        let q = |i: usize| {
            let r = tf.transforms[i].rotation.unwrap();
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r.w, r.x, r.y, r.z))
        };
        let tr = tf.transforms[2].translation.unwrap();
        let tip = q(1) * (V3::new(tr.x, tr.y, tr.z) + q(2) * V3::new(0.0, 0.0, -0.2));
        assert!((tip - sb.pendulum_tip(0.3, 2.0)).norm() < 1e-12);
    }

    #[test]
    fn scene_has_ghosts_only_with_a_plan() {
        let s = b();
        let none = s.scene(0.5, &Plan::default());
        let pred = none.entities.iter().find(|e| e.id == "prediction").unwrap();
        assert!(pred.lines.is_empty() && pred.cylinders.is_empty());
        let mut p = Plan {
            n: 3,
            dt: 0.05,
            ..Default::default()
        };
        p.predicted[2] = [0.0, PI as f32];
        let with = s.scene(0.5, &p);
        let pred = with.entities.iter().find(|e| e.id == "prediction").unwrap();
        assert_eq!(pred.lines[0].points.len(), 3);
        assert_eq!(pred.cylinders.len(), 2);
        let top = &pred.lines[0].points[2];
        assert!((top.z - (HUB + 0.2)).abs() < 1e-6);
        let refe = with.entities.iter().find(|e| e.id == "reference").unwrap();
        assert_eq!(refe.lines[0].points.len(), 3);
    }
}
