//! Failure artefacts: the exact QP of a tick (stage data, bounds, warm start), its estimate,
//! the MPC settings and what happened, as JSON; and its re-solution with any backend.
//!
//! The runtime writes one per failed tick as an MCAP attachment; `qube qp replay` reads it back
//! and re-solves it. Non-finite numbers (the infinite "no bound" entries, a NaN estimate) are
//! written as the strings `"inf"`, `"-inf"`, `"nan"`, since JSON has no such numbers and a
//! silent `null` would not read back.

use super::outcome::{FallbackReason, TickOutcome};
use super::settings::LtvSettings;
use nalgebra::SMatrix;
use qube_ocp::qp::{OcpQp, OcpSolution, QpInfo, QpSolver, QpStatus, SoftBounds, Stage, Terminal};
use qube_plant::State;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::time::Duration;

/// Artefact format version (bump on an incompatible change).
pub const ARTEFACT_VERSION: u32 = 1;

/// An `f64` that survives JSON when not finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl Serialize for Num {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = self.0;
        if v.is_finite() {
            s.serialize_f64(v)
        } else if v.is_nan() {
            s.serialize_str("nan")
        } else if v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }
}

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            N(f64),
            S(String),
        }
        match Repr::deserialize(d)? {
            Repr::N(v) => Ok(Num(v)),
            Repr::S(s) => match s.as_str() {
                "nan" => Ok(Num(f64::NAN)),
                "inf" => Ok(Num(f64::INFINITY)),
                "-inf" => Ok(Num(f64::NEG_INFINITY)),
                other => Err(serde::de::Error::custom(format!("not a number: `{other}`"))),
            },
        }
    }
}

/// A matrix, column-major.
pub type Mat = Vec<Num>;

fn enc<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> Mat {
    m.as_slice().iter().map(|&v| Num(v)).collect()
}

fn dec<const R: usize, const C: usize>(
    m: &[Num],
    what: &str,
) -> Result<SMatrix<f64, R, C>, ArtefactError> {
    if m.len() != R * C {
        return Err(ArtefactError::Shape {
            what: what.to_string(),
            want: R * C,
            got: m.len(),
        });
    }
    Ok(SMatrix::from_iterator(m.iter().map(|v| v.0)))
}

/// A soft bound block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoftData {
    pub lo: Mat,
    pub hi: Mat,
    pub l1: Mat,
    pub l2: Mat,
}

/// One QP stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageData {
    pub a: Mat,
    pub b: Mat,
    pub c: Mat,
    pub q: Mat,
    pub s: Mat,
    pub r: Mat,
    pub qv: Mat,
    pub rv: Mat,
    pub u_lo: Mat,
    pub u_hi: Mat,
    pub x_lo: Mat,
    pub x_hi: Mat,
    pub soft: SoftData,
}

/// The terminal stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TerminalData {
    pub q: Mat,
    pub qv: Mat,
    pub x_lo: Mat,
    pub x_hi: Mat,
    pub soft: SoftData,
}

/// A whole OCP-QP (`NX = 4`, `NU = 1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QpData {
    pub x0: Mat,
    pub stages: Vec<StageData>,
    pub terminal: TerminalData,
}

/// A primal-dual point (the warm start).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolutionData {
    pub x: Vec<Mat>,
    pub u: Vec<Mat>,
    pub lam: Vec<Mat>,
}

/// What the solver reported on the failed tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoData {
    pub status: QpStatus,
    pub iterations: usize,
    pub solve_time_us: f64,
    pub primal_residual: Num,
    pub dual_residual: Num,
    pub objective: Num,
}

impl From<&QpInfo> for InfoData {
    fn from(i: &QpInfo) -> Self {
        Self {
            status: i.status,
            iterations: i.iterations,
            solve_time_us: i.solve_time.as_secs_f64() * 1e6,
            primal_residual: Num(i.primal_residual),
            dual_residual: Num(i.dual_residual),
            objective: Num(i.objective),
        }
    }
}

/// The outcome of the tick, serialisable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum OutcomeData {
    Solved {
        u: Num,
        iterations: usize,
        time_us: f64,
    },
    Fallback {
        reason: FallbackReason,
    },
}

impl From<&TickOutcome> for OutcomeData {
    fn from(o: &TickOutcome) -> Self {
        match *o {
            TickOutcome::Solved {
                u,
                iterations,
                time,
            } => OutcomeData::Solved {
                u: Num(u),
                iterations,
                time_us: time.as_secs_f64() * 1e6,
            },
            TickOutcome::Fallback { reason } => OutcomeData::Fallback { reason },
        }
    }
}

/// Errors in reading an artefact.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArtefactError {
    /// An array has the wrong number of entries.
    #[error("artefact: {what} has {got} entries, expected {want}")]
    Shape {
        /// Which array.
        what: String,
        /// Entries expected.
        want: usize,
        /// Entries found.
        got: usize,
    },
    /// The JSON could not be parsed.
    #[error("artefact: {0}")]
    Json(String),
    #[error(
        "artefact: version {0} is not supported (this build reads version {ARTEFACT_VERSION})"
    )]
    /// The artefact's format version is not the one this build reads.
    Version(u32),
    /// The warm start's horizon differs from the QP's.
    #[error("artefact: the warm start has horizon {got}, the QP {want}")]
    WarmHorizon {
        /// The QP's horizon.
        want: usize,
        /// The warm start's horizon.
        got: usize,
    },
}

/// Everything needed to reproduce a tick's QP solve offline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QpArtefact {
    /// Format version ([`ARTEFACT_VERSION`] when written by this build).
    pub version: u32,
    /// The backend that ran the tick.
    pub solver: String,
    /// Time of the sample \[s\].
    pub t: Num,
    /// The estimate as it entered the QP (after branch alignment).
    pub estimate: Mat,
    /// The LTV-MPC settings of the tick.
    pub settings: LtvSettings,
    /// The tick's outcome, if the tick finished.
    pub outcome: Option<OutcomeData>,
    /// The QP solver's report, if the solver ran.
    pub info: Option<InfoData>,
    /// The QP as it was handed to the solver.
    pub qp: QpData,
    /// The warm start the solver was given, if any.
    pub warm: Option<SolutionData>,
}

/// The two directions between a QP part and its data record, written from one list of the
/// fields they share (field `f` decodes with the label `{prefix}f` in its error; the soft
/// bounds are a nested record).
macro_rules! codec {
    ($enc:ident, $dec:ident, $ty:ident<$($g:literal),*>, $data:ident { $($f:ident),* } $(, $soft:ident)?) => {
        fn $enc(v: &$ty<$($g),*>) -> $data {
            $data {
                $($f: enc(&v.$f),)*
                $($soft: soft_enc(&v.$soft),)?
            }
        }
        fn $dec(d: &$data, prefix: &str) -> Result<$ty<$($g),*>, ArtefactError> {
            Ok($ty::<$($g),*> {
                $($f: dec(&d.$f, &format!("{prefix}{}", stringify!($f)))?,)*
                $($soft: soft_dec(&d.$soft, &format!("{prefix}soft."))?,)?
            })
        }
    };
}

codec!(
    soft_enc,
    soft_dec,
    SoftBounds<4>,
    SoftData { lo, hi, l1, l2 }
);
codec!(
    stage_enc,
    stage_dec,
    Stage<4, 1>,
    StageData { a, b, c, q, s, r, qv, rv, u_lo, u_hi, x_lo, x_hi },
    soft
);
codec!(
    terminal_enc,
    terminal_dec,
    Terminal<4>,
    TerminalData { q, qv, x_lo, x_hi },
    soft
);

impl QpData {
    pub fn from_qp(qp: &OcpQp<4, 1>) -> Self {
        Self {
            x0: enc(&qp.x0),
            stages: qp.stages.iter().map(stage_enc).collect(),
            terminal: terminal_enc(&qp.terminal),
        }
    }

    pub fn to_qp(&self) -> Result<OcpQp<4, 1>, ArtefactError> {
        let stages = (self.stages.iter().enumerate())
            .map(|(k, d)| stage_dec(d, &format!("stage {k}.")))
            .collect::<Result<_, _>>()?;
        Ok(OcpQp {
            x0: dec(&self.x0, "x0")?,
            stages,
            terminal: terminal_dec(&self.terminal, "terminal.")?,
        })
    }
}

impl SolutionData {
    pub fn from_solution(s: &OcpSolution<4, 1>) -> Self {
        Self {
            x: s.x.iter().map(enc).collect(),
            u: s.u.iter().map(enc).collect(),
            lam: s.lam.iter().map(enc).collect(),
        }
    }

    pub fn to_solution(&self) -> Result<OcpSolution<4, 1>, ArtefactError> {
        let n = self.u.len();
        if self.x.len() != n + 1 || self.lam.len() != n + 1 {
            return Err(ArtefactError::Shape {
                what: "warm start x/lam".into(),
                want: n + 1,
                got: self.x.len().min(self.lam.len()),
            });
        }
        let mut s = OcpSolution::new(n);
        for (k, v) in self.x.iter().enumerate() {
            s.x[k] = dec::<4, 1>(v, "warm.x")?;
        }
        for (k, v) in self.u.iter().enumerate() {
            s.u[k] = dec::<1, 1>(v, "warm.u")?;
        }
        for (k, v) in self.lam.iter().enumerate() {
            s.lam[k] = dec::<4, 1>(v, "warm.lam")?;
        }
        Ok(s)
    }
}

impl QpArtefact {
    /// Capture a tick (allocates).
    #[allow(clippy::too_many_arguments)]
    pub fn capture(
        qp: &OcpQp<4, 1>,
        warm: Option<&OcpSolution<4, 1>>,
        estimate: &State,
        t: f64,
        settings: &LtvSettings,
        outcome: Option<TickOutcome>,
        info: Option<&QpInfo>,
        solver: &str,
    ) -> Self {
        Self {
            version: ARTEFACT_VERSION,
            solver: solver.to_string(),
            t: Num(t),
            estimate: enc(estimate),
            settings: *settings,
            outcome: outcome.as_ref().map(OutcomeData::from),
            info: info.map(InfoData::from),
            qp: QpData::from_qp(qp),
            warm: warm.map(SolutionData::from_solution),
        }
    }

    /// The artefact as JSON (what [`QpArtefact::from_json`] reads).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("an artefact always serialises")
    }

    /// Read an artefact back; checks the version and the arrays' shapes.
    pub fn from_json(text: &str) -> Result<Self, ArtefactError> {
        let a: Self = serde_json::from_str(text).map_err(|e| ArtefactError::Json(e.to_string()))?;
        if a.version != ARTEFACT_VERSION {
            return Err(ArtefactError::Version(a.version));
        }
        Ok(a)
    }

    /// The estimate of the tick.
    pub fn estimate(&self) -> Result<State, ArtefactError> {
        dec(&self.estimate, "estimate")
    }

    /// Re-solve the captured QP with `solver` (warm-started as on the tick), optionally under
    /// a time limit. Returns the solver's report and the solution.
    pub fn replay<S: QpSolver<4, 1> + ?Sized>(
        &self,
        solver: &mut S,
    ) -> Result<(QpInfo, OcpSolution<4, 1>), ArtefactError> {
        let qp = self.qp.to_qp()?;
        let warm = self.warm.as_ref().map(|w| w.to_solution()).transpose()?;
        if let Some(w) = &warm {
            if w.u.len() != qp.horizon() {
                return Err(ArtefactError::WarmHorizon {
                    want: qp.horizon(),
                    got: w.u.len(),
                });
            }
        }
        let mut sol = OcpSolution::new(qp.horizon());
        let info = solver.solve(&qp, warm.as_ref(), &mut sol);
        Ok((info, sol))
    }

    /// The MPC input the solution of a replay implies: the nominal input of stage 0 is not
    /// stored, so this is the QP's `du_0` (a deviation).
    pub fn first_deviation(sol: &OcpSolution<4, 1>) -> f64 {
        sol.u.first().map_or(f64::NAN, |u| u[0])
    }

    /// How long the tick's solve took, if it reached the solver.
    pub fn solve_time(&self) -> Option<Duration> {
        self.info
            .as_ref()
            .map(|i| Duration::from_secs_f64(i.solve_time_us * 1e-6))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix4, Vector4};

    #[test]
    fn non_finite_numbers_survive_json() {
        let v = vec![
            Num(1.5),
            Num(f64::INFINITY),
            Num(f64::NEG_INFINITY),
            Num(f64::NAN),
        ];
        let j = serde_json::to_string(&v).unwrap();
        assert_eq!(j, r#"[1.5,"inf","-inf","nan"]"#);
        let back: Vec<Num> = serde_json::from_str(&j).unwrap();
        assert_eq!(back[0].0, 1.5);
        assert_eq!(back[1].0, f64::INFINITY);
        assert_eq!(back[2].0, f64::NEG_INFINITY);
        assert!(back[3].0.is_nan());
        assert!(serde_json::from_str::<Num>(r#""one""#).is_err());
    }

    #[test]
    fn qp_roundtrips_exactly() {
        let mut qp = OcpQp::<4, 1>::new(3);
        for (k, st) in qp.stages.iter_mut().enumerate() {
            st.a = Matrix4::from_fn(|i, j| (i * 4 + j + k) as f64 * 0.1 + 1.0 / 3.0);
            st.b = Vector4::new(0.1, -0.2, 3.0, 1e-17);
            st.c = Vector4::repeat(k as f64 * std::f64::consts::PI);
            st.u_lo[0] = -10.0;
            st.soft.hi[0] = 2.0;
            st.soft.l1[0] = 100.0;
        }
        qp.x0 = Vector4::new(0.1, 0.2, 0.3, f64::MIN_POSITIVE);
        qp.terminal.q = Matrix4::identity() * 7.0;
        let d = QpData::from_qp(&qp);
        let j = serde_json::to_string(&d).unwrap();
        let back: QpData = serde_json::from_str(&j).unwrap();
        assert_eq!(back.to_qp().unwrap(), qp);
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let qp = OcpQp::<4, 1>::new(2);
        let mut d = QpData::from_qp(&qp);
        d.stages[1].a.pop();
        let e = d.to_qp().unwrap_err();
        assert!(e.to_string().contains("stage 1.a"), "{e}");
    }
}
