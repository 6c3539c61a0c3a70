//! The controllers a runtime runs, designed from `Params` and a typed design: the upright
//! stabiliser (report sections 8.1, 9.1, 9.2, 9.6) and the arm PID with the pendulum hanging
//! (section 6). A scenario's `[controller.stabiliser]` and `[controller.tracker]` resolve to
//! these designs, and `qube freq closed` models its loop from the same gains, so the
//! controller that ran and its model curve cannot disagree.

use super::DesignFailure;
use crate::closed_loop::LoopController;
use crate::lqr::{self, Gain};
use crate::pid::{self, PidAnalysis, PidGains, PidSpec};
use crate::spec::{DesignSpec, LqrSpec};
use nalgebra::{DMatrix, RowVector4, SMatrix, Vector4};
use qube_plant::lti::{eig_by_real_part, LinearPlant, Ss, Tf, C64};
use qube_plant::Params;

/// Where a plain state-feedback gain `u = -K (x - x_ref)` comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FeedbackDesign {
    /// LQR (8.1.2) with `Q = diag(q)` and input weight `r`.
    Lqr {
        /// Diagonal of `Q` on `[theta, alpha, theta_dot, alpha_dot]`.
        q: [f64; 4],
        /// Input weight `R` [1/V^2].
        r: f64,
    },
    /// Pole placement (8.1.1).
    Place {
        /// Closed-loop poles [1/s].
        poles: [C64; 4],
    },
    /// A given gain (data, not a design), under the name of the design it stands for.
    Given {
        /// The design's name for the summary (`lqr`, `pp`).
        name: &'static str,
        /// The gain `K` [V/rad, V s/rad].
        k: [f64; 4],
    },
}

/// Where an integral-extended gain `u = -[K, k_z] [x - x_ref; z]` comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IntegralDesign {
    /// Extended LQR (9.2).
    Lqr(LqrSpec),
    /// Extended pole placement (9.1): the four poles plus the integral state's.
    Place {
        /// The four poles of the plain design [1/s].
        poles: [C64; 4],
        /// The pole of the integral state [1/s].
        integral_pole: f64,
    },
    /// A given gain `[K, k_z]`, under the name of the design it stands for.
    Given {
        /// The design's name for the summary (`lqr_integral`, `pp_integral`).
        name: &'static str,
        /// The gain `[K, k_z]`.
        k5: [f64; 5],
    },
}

/// Where a PID's gains come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PidDesign {
    /// Given gains (validated).
    Given(PidGains),
    /// The Bode-criterion design (report section 6) for this spec.
    Bode(PidSpec),
}

/// A stabiliser design.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StabiliserDesign {
    /// Plain state feedback.
    StateFeedback(FeedbackDesign),
    /// State feedback with the integral state `z_dot = theta_ref - theta`.
    Integral(IntegralDesign),
    /// Inner state feedback plus the outer PID on the arm (9.6), designed on the upright loop
    /// closed by the inner gain.
    WithPid {
        /// The inner state feedback.
        inner: FeedbackDesign,
        /// The outer PID.
        pid: PidDesign,
    },
}

/// The gains a [`StabiliserDesign`] resolves to. The runtime builds its controller from
/// these and `qube freq closed` its closed-loop model curve
/// ([`StabiliserGains::loop_controller`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StabiliserGains {
    /// `u = -K (x - x_ref)`.
    StateFeedback {
        /// The design's name for the summary (`lqr`, `pp`, ...).
        name: &'static str,
        /// The gain `K` [V/rad, V s/rad].
        k: [f64; 4],
    },
    /// State feedback plus the integral state `z_dot = theta_ref - theta` with gain `kz`.
    Integral {
        /// The design's name for the summary.
        name: &'static str,
        /// The gain `K`.
        k: [f64; 4],
        /// The integral gain `k_z` [V/(rad s)].
        kz: f64,
    },
    /// Inner state feedback plus the outer PID on the arm, whose output enters with `sign`.
    WithPid {
        /// The design's name for the summary.
        name: &'static str,
        /// The inner gain `K`.
        k: [f64; 4],
        /// The outer PID's gains.
        pid: PidGains,
        /// Sign of the PID's output (-1 around the upright loop).
        sign: f64,
    },
}

/// The kinds of stabiliser, for choosing one by name (`qube freq closed --controller`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StabiliserKind {
    /// Plain LQR (8.1.2).
    Lqr,
    /// Plain pole placement (8.1.1).
    Pp,
    /// Integral-extended LQR (9.2).
    LqrIntegral,
    /// Integral-extended pole placement (9.1).
    PpIntegral,
    /// Pole placement plus the outer PID (9.6).
    PpPid,
    /// LQR plus the outer PID (9.6).
    LqrPid,
}

impl FeedbackDesign {
    /// The LQR of `spec` (`[lqr]`: `Q`, `R`).
    pub fn lqr(spec: &DesignSpec) -> Self {
        FeedbackDesign::Lqr {
            q: spec.lqr.q,
            r: spec.lqr.r,
        }
    }

    /// The pole placement of `spec` (`[place]` poles).
    pub fn place(spec: &DesignSpec) -> Self {
        FeedbackDesign::Place {
            poles: DesignSpec::poles(&spec.place.poles),
        }
    }

    /// The design's name for the summary.
    pub fn name(&self) -> &'static str {
        match self {
            FeedbackDesign::Lqr { .. } => "lqr",
            FeedbackDesign::Place { .. } => "pp",
            FeedbackDesign::Given { name, .. } => name,
        }
    }

    /// The gain `K` and the continuous closed-loop poles (eigenvalues of `A - B K`) on
    /// `plant`: the one design call behind [`FeedbackDesign::gain`] and `qube design`'s report.
    pub fn design(&self, plant: &LinearPlant) -> Result<Gain<4>, DesignFailure> {
        Ok(match self {
            FeedbackDesign::Lqr { q, r } => lqr::lqr(plant, q, *r)?,
            FeedbackDesign::Place { poles } => lqr::place_state(plant, poles)?,
            FeedbackDesign::Given { k, .. } => given(k, &lqr::dm(&plant.a), &lqr::dm(&plant.b))?,
        })
    }

    /// The gain `K` on the model of `p` linearised upright.
    pub fn gain(&self, p: &Params) -> Result<[f64; 4], DesignFailure> {
        let g = self.design(&LinearPlant::upright(p)?)?;
        Ok([g.k[0], g.k[1], g.k[2], g.k[3]])
    }
}

impl IntegralDesign {
    /// The extended LQR of `spec` (`[lqr]` with its `q_integral`).
    pub fn lqr(spec: &DesignSpec) -> Self {
        IntegralDesign::Lqr(spec.lqr)
    }

    /// The extended pole placement of `spec` (`[place]` with its `integral_pole`).
    pub fn place(spec: &DesignSpec) -> Self {
        IntegralDesign::Place {
            poles: DesignSpec::poles(&spec.place.poles),
            integral_pole: spec.place.integral_pole,
        }
    }

    /// The design's name for the summary.
    pub fn name(&self) -> &'static str {
        match self {
            IntegralDesign::Lqr(_) => "lqr_integral",
            IntegralDesign::Place { .. } => "pp_integral",
            IntegralDesign::Given { name, .. } => name,
        }
    }

    /// The gain `[K, k_z]` and the continuous closed-loop poles of the extended system on
    /// `plant` (the one design call behind [`IntegralDesign::gain`] and the report).
    pub fn design(&self, plant: &LinearPlant) -> Result<Gain<5>, DesignFailure> {
        Ok(match self {
            IntegralDesign::Lqr(l) => lqr::lqr_integral(plant, &l.q, l.q_integral, l.r)?,
            IntegralDesign::Place {
                poles,
                integral_pole,
            } => lqr::place_integral(plant, poles, *integral_pole)?,
            IntegralDesign::Given { k5, .. } => {
                let (a5, b5) = plant.integral_extended();
                given(k5, &a5, &b5)?
            }
        })
    }

    /// The gain `[K, k_z]` on the model of `p` linearised upright.
    pub fn gain(&self, p: &Params) -> Result<[f64; 5], DesignFailure> {
        let g = self.design(&LinearPlant::upright(p)?)?;
        Ok([g.k[0], g.k[1], g.k[2], g.k[3], g.k[4]])
    }
}

/// A given gain (finite) with the poles it gives `a - b k`.
fn given<const N: usize>(
    k: &[f64; N],
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
) -> Result<Gain<N>, DesignFailure> {
    if k.iter().any(|v| !v.is_finite()) {
        return Err(DesignFailure::GainNotFinite);
    }
    let k = SMatrix::<f64, 1, N>::from_row_slice(k);
    let acl = a - b * lqr::dm(&k);
    Ok(Gain {
        k,
        poles: eig_by_real_part(&acl)?,
    })
}

impl PidDesign {
    /// The arm PID with the pendulum hanging (report section 6): the Bode design on
    /// `theta / V` linearised hanging down, or the given gains; validated.
    pub fn arm(&self, p: &Params) -> Result<PidGains, DesignFailure> {
        self.on(&pid::theta_over_v_down(p)?)
    }

    /// The arm PID of [`PidDesign::arm`] with its analysis on the same loop (crossover,
    /// phase margin, closed-loop poles: what `qube design` reports).
    pub fn arm_analysis(&self, p: &Params) -> Result<PidAnalysis, DesignFailure> {
        let g = pid::theta_over_v_down(p)?;
        Ok(pid::analyse(&g, &self.on(&g)?)?)
    }

    /// The gains on the loop `g` (designed or given), validated.
    fn on(&self, g: &Tf) -> Result<PidGains, DesignFailure> {
        let gains = match self {
            PidDesign::Given(gains) => *gains,
            PidDesign::Bode(spec) => pid::design_ifb(g, spec)?,
        };
        gains.validate()?;
        Ok(gains)
    }

    /// The outer arm PID around `u = -K x` upright (9.6): the Bode design on
    /// `-theta / v = -C (sI - A + BK)^-1 B` (the sign is applied by the controller, see
    /// [`StabiliserGains::WithPid`]), or the given gains; validated.
    pub fn upright(&self, p: &Params, k: &[f64; 4]) -> Result<PidGains, DesignFailure> {
        let g = match self {
            PidDesign::Given(g) => *g,
            PidDesign::Bode(spec) => {
                let plant = LinearPlant::upright(p)?;
                let kr = RowVector4::new(k[0], k[1], k[2], k[3]);
                let acl = plant.a - plant.b * kr;
                let tf =
                    Ss::from_fixed(&acl, &plant.b, &Vector4::new(-1.0, 0.0, 0.0, 0.0), 0.0).tf()?;
                pid::design_ifb(&tf, spec)?
            }
        };
        g.validate()?;
        Ok(g)
    }
}

impl StabiliserDesign {
    /// The design of `kind` with the defaults of `spec` (the design file's: the report's
    /// weights and poles; the outer PID by [`PidSpec::UPRIGHT`]).
    pub fn of_kind(kind: StabiliserKind, spec: &DesignSpec) -> Self {
        let lqr = FeedbackDesign::lqr(spec);
        let pp = FeedbackDesign::place(spec);
        let pid = PidDesign::Bode(PidSpec::UPRIGHT);
        match kind {
            StabiliserKind::Lqr => StabiliserDesign::StateFeedback(lqr),
            StabiliserKind::Pp => StabiliserDesign::StateFeedback(pp),
            StabiliserKind::LqrIntegral => StabiliserDesign::Integral(IntegralDesign::lqr(spec)),
            StabiliserKind::PpIntegral => StabiliserDesign::Integral(IntegralDesign::place(spec)),
            StabiliserKind::PpPid => StabiliserDesign::WithPid { inner: pp, pid },
            StabiliserKind::LqrPid => StabiliserDesign::WithPid { inner: lqr, pid },
        }
    }

    /// Which kind of stabiliser this is (a given gain is of the kind it stands for).
    pub fn kind(&self) -> StabiliserKind {
        let integral = |name: &str| {
            if name.starts_with("lqr") {
                StabiliserKind::LqrIntegral
            } else {
                StabiliserKind::PpIntegral
            }
        };
        match self {
            StabiliserDesign::StateFeedback(f) if f.name() == "lqr" => StabiliserKind::Lqr,
            StabiliserDesign::StateFeedback(_) => StabiliserKind::Pp,
            StabiliserDesign::Integral(i) => integral(i.name()),
            StabiliserDesign::WithPid { inner, .. } if inner.name() == "lqr" => {
                StabiliserKind::LqrPid
            }
            StabiliserDesign::WithPid { .. } => StabiliserKind::PpPid,
        }
    }

    /// Resolve the gains on the model of `p` (design or given), validated. An outer PID's
    /// failure is [`DesignFailure::OuterPid`] (its message starts with `pid: `).
    pub fn gains(&self, p: &Params) -> Result<StabiliserGains, DesignFailure> {
        Ok(match self {
            StabiliserDesign::StateFeedback(f) => StabiliserGains::StateFeedback {
                name: f.name(),
                k: f.gain(p)?,
            },
            StabiliserDesign::Integral(i) => {
                let k5 = i.gain(p)?;
                StabiliserGains::Integral {
                    name: i.name(),
                    k: [k5[0], k5[1], k5[2], k5[3]],
                    kz: k5[4],
                }
            }
            StabiliserDesign::WithPid { inner, pid } => {
                let k = inner.gain(p)?;
                StabiliserGains::WithPid {
                    name: inner.name(),
                    k,
                    pid: pid
                        .upright(p, &k)
                        .map_err(|e| DesignFailure::OuterPid(Box::new(e)))?,
                    sign: -1.0,
                }
            }
        })
    }
}

impl StabiliserGains {
    /// The controller of the linear arm-loop model ([`crate::closed_loop::ArmLoop`]).
    pub fn loop_controller(&self) -> LoopController {
        match *self {
            StabiliserGains::StateFeedback { k, .. } => {
                LoopController::StateFeedback { k, kz: None }
            }
            StabiliserGains::Integral { k, kz, .. } => {
                LoopController::StateFeedback { k, kz: Some(kz) }
            }
            StabiliserGains::WithPid { k, pid, sign, .. } => LoopController::PidPlusStateFeedback {
                k,
                gains: pid,
                sign,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default designs are the report's, the same gains `Designs::compute` reports.
    #[test]
    fn default_designs_match_the_design_report() {
        let p = Params::default();
        let spec = DesignSpec::default();
        let d = super::super::Designs::compute(&p, &spec).unwrap();
        let k = |kind| StabiliserDesign::of_kind(kind, &spec).gains(&p).unwrap();
        match k(StabiliserKind::Lqr) {
            StabiliserGains::StateFeedback { name: "lqr", k } => {
                assert_eq!(k.as_slice(), d.lqr.k.as_slice())
            }
            other => panic!("{other:?}"),
        }
        match k(StabiliserKind::PpIntegral) {
            StabiliserGains::Integral {
                name: "pp_integral",
                k,
                kz,
            } => {
                assert_eq!(&k[..], &d.place_integral.k.as_slice()[..4]);
                assert_eq!(kz, d.place_integral.k[4]);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            PidDesign::Bode(spec.pid_spec).arm(&p).unwrap(),
            d.pid_design
        );
        for kind in [
            StabiliserKind::Lqr,
            StabiliserKind::Pp,
            StabiliserKind::LqrIntegral,
            StabiliserKind::PpIntegral,
            StabiliserKind::PpPid,
            StabiliserKind::LqrPid,
        ] {
            assert_eq!(StabiliserDesign::of_kind(kind, &spec).kind(), kind);
        }
    }

    #[test]
    fn failures_are_typed_and_name_the_outer_pid() {
        let p = Params::default();
        let given = StabiliserDesign::StateFeedback(FeedbackDesign::Given {
            name: "lqr",
            k: [f64::NAN, 0.0, 0.0, 0.0],
        });
        assert_eq!(given.gains(&p).unwrap_err(), DesignFailure::GainNotFinite);
        let bad_pid = StabiliserDesign::WithPid {
            inner: FeedbackDesign::Lqr {
                q: spec_q(),
                r: 1.0,
            },
            pid: PidDesign::Given(PidGains {
                kp: -1.0,
                ..PidGains::REPORT
            }),
        };
        let e = bad_pid.gains(&p).unwrap_err();
        assert!(matches!(e, DesignFailure::OuterPid(_)), "{e:?}");
        assert!(e.to_string().starts_with("pid: "), "{e}");
        assert!(std::error::Error::source(&e).is_some());
    }

    fn spec_q() -> [f64; 4] {
        DesignSpec::default().lqr.q
    }
}
