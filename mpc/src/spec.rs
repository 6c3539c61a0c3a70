//! The design file: weights, poles, noise covariances and PID settings of every design, with
//! the report's values as defaults. TOML, every section and key optional, unknown keys
//! rejected, validated like the parameter file (errors name the file and the key).
//!
//! ```toml
//! [lqr]
//! q = [0.0222222, 0.5, 0.01, 0.333333]   # diag of Q on [theta, alpha, theta_dot, alpha_dot]
//! r = 1.0
//! q_integral = 20.0                       # fifth weight, on z = int(theta_ref - theta)
//!
//! [place]
//! poles = [[-30.0, 0.0], [-20.0, 0.0], [-3.2, 2.4], [-3.2, -2.4]]   # [re, im]
//! integral_pole = -20.0
//!
//! [luenberger]
//! poles = [[-200.0, 0.0], [-200.0, 0.0], [-100.0, 0.0], [-100.0, 0.0]]
//!
//! [kalman]
//! q = [[...4 numbers...], ...]            # 4x4 process noise (8.2.3)
//! r = [7.84e-7, 7.84e-7]
//! q_disturbance = 20.0                    # input-disturbance noise of the offset-free filter, V^2/s
//!
//! [pid]                                   # gains to analyse (section 6)
//! kp = 6.2
//! ki = 6.3
//! kd = 1.5
//! n = 20.0
//!
//! [pid_spec]                              # Bode-criterion spec to design for
//! crossover_rad_s = 4.0
//! phase_margin_deg = 75.0
//! ti_over_td = 4.0
//! n = 20.0
//!
//! [ekf]
//! q = [[...], ...]                        # section 11, symmetrised
//! r = [7.84e-7, 7.84e-7]
//! substeps = 1
//!
//! [filter]
//! cutoff_hz = 100.0
//! ```

use crate::kalman::{
    report_luenberger_poles, DEFAULT_Q_DISTURBANCE, REPORT_Q_EKF, REPORT_Q_KF, REPORT_R,
};
use crate::linalg::C64;
use crate::lqr::{report_place_poles, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_Q, REPORT_LQR_R};
use crate::pid::{PidGains, PidSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors from loading or validating a design file.
#[derive(Debug, thiserror::Error)]
pub enum DesignFileError {
    /// The file could not be read (or is not a regular file, or is too large).
    #[error(transparent)]
    Read(#[from] qube_plant::files::ReadError),
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: key `{key}`: {problem}")]
    Invalid {
        file: PathBuf,
        key: String,
        problem: String,
    },
}

/// LQR weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LqrSpec {
    pub q: [f64; 4],
    pub r: f64,
    pub q_integral: f64,
}

impl Default for LqrSpec {
    fn default() -> Self {
        Self {
            q: REPORT_LQR_Q,
            r: REPORT_LQR_R,
            q_integral: REPORT_LQR_INTEGRAL_Q,
        }
    }
}

fn to_pairs(p: &[C64; 4]) -> [[f64; 2]; 4] {
    p.map(|c| [c.re, c.im])
}

/// Pole-placement poles, `[re, im]` each.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlaceSpec {
    pub poles: [[f64; 2]; 4],
    pub integral_pole: f64,
}

impl Default for PlaceSpec {
    fn default() -> Self {
        Self {
            poles: to_pairs(&report_place_poles()),
            integral_pole: -20.0,
        }
    }
}

/// Luenberger observer poles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObserverSpec {
    pub poles: [[f64; 2]; 4],
}

impl Default for ObserverSpec {
    fn default() -> Self {
        Self {
            poles: to_pairs(&report_luenberger_poles()),
        }
    }
}

/// Noise covariances of a Kalman filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    pub q: [[f64; 4]; 4],
    pub r: [f64; 2],
    /// Process-noise density of the input-disturbance state of the offset-free filter
    /// [V^2/s] (see [`crate::kalman::DEFAULT_Q_DISTURBANCE`]).
    pub q_disturbance: f64,
}

/// The EKF settings of the file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EkfSpec {
    pub q: [[f64; 4]; 4],
    pub r: [f64; 2],
    pub substeps: usize,
}

impl Default for EkfSpec {
    fn default() -> Self {
        Self {
            q: REPORT_Q_EKF,
            r: REPORT_R,
            substeps: 1,
        }
    }
}

/// Filtered-derivative settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSpec {
    pub cutoff_hz: f64,
}

impl Default for FilterSpec {
    fn default() -> Self {
        Self { cutoff_hz: 100.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct KalmanSection {
    q: [[f64; 4]; 4],
    r: [f64; 2],
    q_disturbance: f64,
}

impl Default for KalmanSection {
    fn default() -> Self {
        Self {
            q: REPORT_Q_KF,
            r: REPORT_R,
            q_disturbance: DEFAULT_Q_DISTURBANCE,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct PidSection {
    kp: f64,
    ki: f64,
    kd: f64,
    n: f64,
}

impl Default for PidSection {
    fn default() -> Self {
        let g = PidGains::REPORT;
        Self {
            kp: g.kp,
            ki: g.ki,
            kd: g.kd,
            n: g.n,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct PidSpecSection {
    crossover_rad_s: f64,
    phase_margin_deg: f64,
    ti_over_td: f64,
    n: f64,
}

impl Default for PidSpecSection {
    fn default() -> Self {
        let s = PidSpec::REPORT;
        Self {
            crossover_rad_s: s.crossover_rad_s,
            phase_margin_deg: s.phase_margin_deg,
            ti_over_td: s.ti_over_td,
            n: s.n,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct DesignFile {
    lqr: LqrSpec,
    place: PlaceSpec,
    luenberger: ObserverSpec,
    kalman: KalmanSection,
    pid: PidSection,
    pid_spec: PidSpecSection,
    ekf: EkfSpec,
    filter: FilterSpec,
}

/// Every design setting; `Default` is the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignSpec {
    pub lqr: LqrSpec,
    pub place: PlaceSpec,
    pub luenberger: ObserverSpec,
    pub kalman: NoiseSpec,
    pub pid: PidGains,
    pub pid_spec: PidSpec,
    pub ekf: EkfSpec,
    pub filter: FilterSpec,
}

impl Default for DesignSpec {
    fn default() -> Self {
        Self::from_file(DesignFile::default())
    }
}

impl DesignSpec {
    fn from_file(f: DesignFile) -> Self {
        Self {
            lqr: f.lqr,
            place: f.place,
            luenberger: f.luenberger,
            kalman: NoiseSpec {
                q: f.kalman.q,
                r: f.kalman.r,
                q_disturbance: f.kalman.q_disturbance,
            },
            pid: PidGains {
                kp: f.pid.kp,
                ki: f.pid.ki,
                kd: f.pid.kd,
                n: f.pid.n,
            },
            pid_spec: PidSpec {
                crossover_rad_s: f.pid_spec.crossover_rad_s,
                phase_margin_deg: f.pid_spec.phase_margin_deg,
                ti_over_td: f.pid_spec.ti_over_td,
                n: f.pid_spec.n,
            },
            ekf: f.ekf,
            filter: f.filter,
        }
    }

    /// Parse and validate a TOML document; `file` names the source in errors.
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, DesignFileError> {
        let f: DesignFile = toml::from_str(text).map_err(|e| DesignFileError::Parse {
            file: file.to_path_buf(),
            message: qube_plant::params::toml_error_line(&e),
        })?;
        let s = Self::from_file(f);
        s.validate(file)?;
        Ok(s)
    }

    /// Load and validate a design file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, DesignFileError> {
        let path = path.as_ref();
        let text = qube_plant::files::read_text(path, qube_plant::files::TOML_LIMIT)?;
        Self::from_toml_str(&text, path)
    }

    /// Poles as complex numbers.
    pub fn poles(p: &[[f64; 2]; 4]) -> [C64; 4] {
        p.map(|[re, im]| C64::new(re, im))
    }

    /// Check every value; the error names the key.
    pub fn validate(&self, file: &Path) -> Result<(), DesignFileError> {
        let bad = |key: String, problem: String| DesignFileError::Invalid {
            file: file.to_path_buf(),
            key,
            problem,
        };
        let finite = |key: String, v: f64| -> Result<(), DesignFileError> {
            if v.is_finite() {
                Ok(())
            } else {
                Err(bad(key, format!("must be finite, got {v}")))
            }
        };
        for (i, v) in self.lqr.q.iter().enumerate() {
            finite(format!("lqr.q[{i}]"), *v)?;
            if *v < 0.0 {
                return Err(bad(format!("lqr.q[{i}]"), format!("must be >= 0, got {v}")));
            }
        }
        for (key, v) in [
            ("lqr.r", self.lqr.r),
            ("lqr.q_integral", self.lqr.q_integral),
        ] {
            finite(key.into(), v)?;
        }
        if self.lqr.r <= 0.0 {
            return Err(bad(
                "lqr.r".into(),
                format!("must be > 0, got {}", self.lqr.r),
            ));
        }
        if self.lqr.q_integral < 0.0 {
            return Err(bad(
                "lqr.q_integral".into(),
                format!("must be >= 0, got {}", self.lqr.q_integral),
            ));
        }
        let check_poles = |section: &str, p: &[[f64; 2]; 4]| -> Result<(), DesignFileError> {
            for (i, [re, im]) in p.iter().enumerate() {
                finite(format!("{section}.poles[{i}]"), *re)?;
                finite(format!("{section}.poles[{i}]"), *im)?;
                if *re >= 0.0 {
                    return Err(bad(
                        format!("{section}.poles[{i}]"),
                        format!("real part must be < 0, got {re}"),
                    ));
                }
                if *im != 0.0 && !p.iter().any(|[r2, i2]| r2 == re && *i2 == -im) {
                    return Err(bad(
                        format!("{section}.poles[{i}]"),
                        format!("complex pole {re} {im:+}i needs its conjugate in the list"),
                    ));
                }
            }
            Ok(())
        };
        check_poles("place", &self.place.poles)?;
        check_poles("luenberger", &self.luenberger.poles)?;
        finite("place.integral_pole".into(), self.place.integral_pole)?;
        if self.place.integral_pole >= 0.0 {
            return Err(bad(
                "place.integral_pole".into(),
                format!("must be < 0, got {}", self.place.integral_pole),
            ));
        }
        let check_cov =
            |section: &str, q: &[[f64; 4]; 4], r: &[f64; 2]| -> Result<(), DesignFileError> {
                for (i, row) in q.iter().enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        finite(format!("{section}.q[{i}][{j}]"), *v)?;
                    }
                }
                if let Err(e) = crate::kalman::check_covariance(&crate::kalman::mat4(q), "q") {
                    return Err(bad(format!("{section}.q"), e.to_string()));
                }
                for (i, v) in r.iter().enumerate() {
                    finite(format!("{section}.r[{i}]"), *v)?;
                    if *v <= 0.0 {
                        return Err(bad(
                            format!("{section}.r[{i}]"),
                            format!("must be > 0, got {v}"),
                        ));
                    }
                }
                Ok(())
            };
        check_cov("kalman", &self.kalman.q, &self.kalman.r)?;
        finite("kalman.q_disturbance".into(), self.kalman.q_disturbance)?;
        if self.kalman.q_disturbance <= 0.0 {
            return Err(bad(
                "kalman.q_disturbance".into(),
                format!("must be > 0, got {}", self.kalman.q_disturbance),
            ));
        }
        check_cov("ekf", &self.ekf.q, &self.ekf.r)?;
        if self.ekf.substeps == 0 {
            return Err(bad("ekf.substeps".into(), "must be >= 1".into()));
        }
        for (key, v) in [
            ("pid.kp", self.pid.kp),
            ("pid.ki", self.pid.ki),
            ("pid.kd", self.pid.kd),
            ("pid.n", self.pid.n),
        ] {
            finite(key.into(), v)?;
            if v <= 0.0 {
                return Err(bad(key.into(), format!("must be > 0, got {v}")));
            }
        }
        let ps = &self.pid_spec;
        for (key, v) in [
            ("pid_spec.crossover_rad_s", ps.crossover_rad_s),
            ("pid_spec.ti_over_td", ps.ti_over_td),
            ("pid_spec.n", ps.n),
        ] {
            finite(key.into(), v)?;
            if v <= 0.0 {
                return Err(bad(key.into(), format!("must be > 0, got {v}")));
            }
        }
        finite("pid_spec.phase_margin_deg".into(), ps.phase_margin_deg)?;
        if !(ps.phase_margin_deg > 0.0 && ps.phase_margin_deg < 180.0) {
            return Err(bad(
                "pid_spec.phase_margin_deg".into(),
                format!("must be in (0, 180), got {}", ps.phase_margin_deg),
            ));
        }
        finite("filter.cutoff_hz".into(), self.filter.cutoff_hz)?;
        if self.filter.cutoff_hz <= 0.0 {
            return Err(bad(
                "filter.cutoff_hz".into(),
                format!("must be > 0, got {}", self.filter.cutoff_hz),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<DesignSpec, DesignFileError> {
        DesignSpec::from_toml_str(s, Path::new("d.toml"))
    }

    #[test]
    fn empty_file_is_the_report() {
        assert_eq!(parse("").unwrap(), DesignSpec::default());
        DesignSpec::default().validate(Path::new("x")).unwrap();
    }

    #[test]
    fn overrides_apply() {
        let s = parse("[lqr]\nr = 2.0\n[place]\nintegral_pole = -15.0\n").unwrap();
        assert_eq!(s.lqr.r, 2.0);
        assert_eq!(s.lqr.q, REPORT_LQR_Q);
        assert_eq!(s.place.integral_pole, -15.0);
    }

    #[test]
    fn errors_name_file_and_key() {
        let e = parse("[lqr]\nrr = 2.0\n").unwrap_err().to_string();
        assert!(e.contains("d.toml") && e.contains("rr"), "{e}");
        let e = parse("[lqr]\nq = [1.0, -1.0, 0.0, 0.0]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("d.toml") && e.contains("lqr.q[1]"), "{e}");
        let e = parse("[place]\npoles = [[-1.0, 1.0], [-2.0, 0.0], [-3.0, 0.0], [-4.0, 0.0]]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("place.poles[0]") && e.contains("conjugate"),
            "{e}"
        );
        let e = parse("[ekf]\nq = [[1.0, 2.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ekf.q") && e.contains("positive semidefinite"),
            "{e}"
        );
        let e = parse("[kalman]\nq_disturbance = 0.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("kalman.q_disturbance"), "{e}");
        let e = parse("[pid]\nkp = 0.0\n").unwrap_err().to_string();
        assert!(e.contains("pid.kp"), "{e}");
        let e = parse("[lqr]\nr = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("d.toml"), "{e}");
    }
}
