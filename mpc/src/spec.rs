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

use crate::estimators::{EkfSettings, FilteredDerivative};
use crate::kalman::{
    report_luenberger_poles, DEFAULT_Q_DISTURBANCE, REPORT_Q_EKF, REPORT_Q_KF, REPORT_R,
};
use crate::lqr::{
    report_place_poles, REPORT_INTEGRAL_POLE, REPORT_LQR_INTEGRAL_Q, REPORT_LQR_Q, REPORT_LQR_R,
};
use crate::pid::{PidGains, PidSpec};
use qube_plant::limits::{short, Limit, OutOfRange};
use qube_plant::lti::C64;
use qube_plant::Params;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Errors from loading or validating a design file (the one settings-file error).
pub type DesignFileError = qube_plant::files::SettingsError;

/// LQR weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LqrSpec {
    /// Diagonal of `Q` on `[theta, alpha, theta_dot, alpha_dot]` (TOML `[lqr] q`, default the
    /// report's `[1/45, 0.5, 0.01, 1/3]`, section 8.1.2).
    pub q: [f64; 4],
    /// Input weight `R` [1/V^2] (TOML `[lqr] r`, default 1).
    pub r: f64,
    /// Weight on the integral state `z` of the extended LQR (TOML `[lqr] q_integral`,
    /// default 20, section 9.2).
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
    /// Closed-loop poles `[re, im]` [1/s] (TOML `[place] poles`, default the report's
    /// section 8.1.1 poles).
    pub poles: [[f64; 2]; 4],
    /// Pole of the integral state [1/s] (TOML `[place] integral_pole`, default -20, section 9.1).
    pub integral_pole: f64,
}

impl Default for PlaceSpec {
    fn default() -> Self {
        Self {
            poles: to_pairs(&report_place_poles()),
            integral_pole: REPORT_INTEGRAL_POLE,
        }
    }
}

/// Luenberger observer poles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObserverSpec {
    /// Observer poles `[re, im]` [1/s] (TOML `[luenberger] poles`, default the report's
    /// section 8.2.2 poles).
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
    /// Process-noise covariance `Q` (4x4, TOML `[kalman] q`, default the report's section 8.2.3).
    pub q: [[f64; 4]; 4],
    /// Measurement-noise variances of theta and alpha [rad^2] (TOML `[kalman] r`, default
    /// `7.84e-7` each: the encoders' quantisation).
    pub r: [f64; 2],
    /// Process-noise density of the input-disturbance state of the offset-free filter
    /// [V^2/s] (see [`crate::kalman::DEFAULT_Q_DISTURBANCE`]).
    pub q_disturbance: f64,
}

/// The EKF settings of the file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EkfSpec {
    /// Process-noise covariance `Q` (4x4, TOML `[ekf] q`, default the report's section 11,
    /// symmetrised).
    pub q: [[f64; 4]; 4],
    /// Measurement-noise variances of theta and alpha [rad^2] (TOML `[ekf] r`, default `7.84e-7`).
    pub r: [f64; 2],
    /// RK4 substeps of the EKF's prediction per sample (TOML `[ekf] substeps`, default 1).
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

impl EkfSpec {
    /// The filter's settings at the sample time of `p` (the initial covariance `P0` the
    /// default's).
    pub fn settings(&self, p: &Params) -> EkfSettings {
        EkfSettings {
            q: crate::kalman::mat4(&self.q),
            r: nalgebra::Matrix2::new(self.r[0], 0.0, 0.0, self.r[1]),
            substeps: self.substeps,
            ..EkfSettings::for_params(p)
        }
    }
}

/// Filtered-derivative settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSpec {
    /// Cutoff of the filtered derivative \[Hz\] (TOML `[filter] cutoff_hz`, default 100).
    pub cutoff_hz: f64,
}

impl Default for FilterSpec {
    fn default() -> Self {
        Self {
            cutoff_hz: FilteredDerivative::REPORT_CUTOFF_HZ,
        }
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
    /// LQR weights (`[lqr]`).
    pub lqr: LqrSpec,
    /// Pole-placement poles (`[place]`).
    pub place: PlaceSpec,
    /// Luenberger poles (`[luenberger]`).
    pub luenberger: ObserverSpec,
    /// Kalman covariances (`[kalman]`).
    pub kalman: NoiseSpec,
    /// PID gains to analyse (`[pid]`).
    pub pid: PidGains,
    /// Bode-criterion spec of the PID design (`[pid_spec]`).
    pub pid_spec: PidSpec,
    /// EKF settings (`[ekf]`).
    pub ekf: EkfSpec,
    /// Filtered-derivative settings (`[filter]`).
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
        let f: DesignFile = toml::from_str(text)
            .map_err(|e| DesignFileError::parse(file, qube_plant::params::toml_error_line(&e)))?;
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

    /// Check every value against its documented range ([`qube_plant::limits`]); the error
    /// names the file, the table, the key, the value in short form and the allowed range.
    pub fn validate(&self, file: &Path) -> Result<(), DesignFileError> {
        self.check()
            .map_err(|source| DesignFileError::invalid(file, source))
    }

    /// [`DesignSpec::validate`] without a file: the first key out of its range.
    pub fn check(&self) -> Result<(), OutOfRange> {
        use qube_plant::limits::common::{FREQ_HZ, RATE, WEIGHT, WEIGHT_POS};
        /// A continuous-time pole [rad/s]: stable, and no faster than 1e5 rad/s (two decades
        /// beyond the 500 Hz loop's Nyquist rate; faster poles only amplify noise and make the
        /// gains overflow).
        const POLE_RE: Limit = Limit::below(-1e5, 0.0)
            .unit("rad/s")
            .why("must be < 0 (a stable pole)");
        const POLE_IM: Limit = Limit::closed(-1e5, 1e5).unit("rad/s");
        /// A covariance entry (the report's are 1e-7 .. 1).
        const COV: Limit = Limit::closed(-1e8, 1e8);
        const COV_POS: Limit = Limit::above(0.0, 1e8);
        const Q_DISTURBANCE: Limit = Limit::above(0.0, 1e8).unit("V^2/s");
        const SUBSTEPS: Limit = Limit::closed(1.0, 1000.0).why("unbounded work per tick");
        const GAIN: Limit = Limit::above(0.0, 1e6);
        const RATIO: Limit = Limit::above(0.0, 1e4);
        const PHASE: Limit = Limit::open(0.0, 180.0).unit("deg");
        let lqr = |e: OutOfRange| e.in_table("lqr");
        WEIGHT.check_each("q", &self.lqr.q).map_err(lqr)?;
        WEIGHT_POS.check("r", self.lqr.r).map_err(lqr)?;
        WEIGHT
            .check("q_integral", self.lqr.q_integral)
            .map_err(lqr)?;
        let check_poles = |section: &str, p: &[[f64; 2]; 4]| -> Result<(), OutOfRange> {
            for (i, [re, im]) in p.iter().enumerate() {
                let key = format!("poles[{i}]");
                let t = |e: OutOfRange| e.in_table(section);
                // A pole at or right of the axis is "must be < 0", not "too large".
                if re.is_finite() && *re >= 0.0 {
                    return Err(OutOfRange::new(
                        key,
                        format!("[{}, {}]", short(*re), short(*im)),
                        "real part must be < 0 (a stable pole)",
                        POLE_RE.allowed(),
                    )
                    .in_table(section));
                }
                POLE_RE.check(&format!("{key}[0]"), *re).map_err(t)?;
                POLE_IM.check(&format!("{key}[1]"), *im).map_err(t)?;
                if *im != 0.0 && !p.iter().any(|[r2, i2]| r2 == re && *i2 == -im) {
                    return Err(OutOfRange::new(
                        key,
                        format!("[{}, {}]", short(*re), short(*im)),
                        format!(
                            "complex pole {} {:+}i needs its conjugate in the list",
                            short(*re),
                            short(*im)
                        ),
                        "real poles or conjugate pairs",
                    )
                    .in_table(section));
                }
            }
            Ok(())
        };
        check_poles("place", &self.place.poles)?;
        check_poles("luenberger", &self.luenberger.poles)?;
        POLE_RE
            .check("integral_pole", self.place.integral_pole)
            .map_err(|e| e.in_table("place"))?;
        let check_cov = |section: &str, q: &[[f64; 4]; 4], r: &[f64; 2]| {
            let t = |e: OutOfRange| e.in_table(section);
            for (i, row) in q.iter().enumerate() {
                COV.check_each(&format!("q[{i}]"), row).map_err(t)?;
            }
            if let Err(e) = crate::kalman::check_covariance(&crate::kalman::mat4(q), "q") {
                return Err(OutOfRange::new(
                    "q",
                    "(matrix)",
                    e.to_string(),
                    "a symmetric positive semidefinite 4x4 matrix",
                )
                .in_table(section));
            }
            COV_POS.check_each("r", r).map_err(t)
        };
        check_cov("kalman", &self.kalman.q, &self.kalman.r)?;
        Q_DISTURBANCE
            .check("q_disturbance", self.kalman.q_disturbance)
            .map_err(|e| e.in_table("kalman"))?;
        check_cov("ekf", &self.ekf.q, &self.ekf.r)?;
        SUBSTEPS
            .check_int("substeps", self.ekf.substeps)
            .map_err(|e| e.in_table("ekf"))?;
        let pid = |e: OutOfRange| e.in_table("pid");
        GAIN.check("kp", self.pid.kp).map_err(pid)?;
        GAIN.check("ki", self.pid.ki).map_err(pid)?;
        GAIN.check("kd", self.pid.kd).map_err(pid)?;
        RATIO.check("n", self.pid.n).map_err(pid)?;
        let ps = &self.pid_spec;
        let spec = |e: OutOfRange| e.in_table("pid_spec");
        RATE.check("crossover_rad_s", ps.crossover_rad_s)
            .map_err(spec)?;
        PHASE
            .check("phase_margin_deg", ps.phase_margin_deg)
            .map_err(spec)?;
        RATIO.check("ti_over_td", ps.ti_over_td).map_err(spec)?;
        RATIO.check("n", ps.n).map_err(spec)?;
        FREQ_HZ
            .check("cutoff_hz", self.filter.cutoff_hz)
            .map_err(|e| e.in_table("filter"))?;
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
        assert!(
            e.starts_with("d.toml: [lqr] q[1] = -1: must be >= 0"),
            "{e}"
        );
        let e = parse("[place]\npoles = [[-1.0, 1.0], [-2.0, 0.0], [-3.0, 0.0], [-4.0, 0.0]]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[place] poles[0]") && e.contains("conjugate"),
            "{e}"
        );
        let e = parse("[ekf]\nq = [[1.0, 2.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[ekf] q") && e.contains("positive semidefinite"),
            "{e}"
        );
        let e = parse("[kalman]\nq_disturbance = 0.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("[kalman] q_disturbance = 0"), "{e}");
        let e = parse("[pid]\nkp = 0.0\n").unwrap_err().to_string();
        assert!(e.contains("[pid] kp = 0: must be > 0"), "{e}");
        let e = parse("[lqr]\nr = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("d.toml"), "{e}");
    }

    /// Issue 15: `q_integral = 1.8e308` panicked the design; now it and its kin are refused
    /// before any design runs, one line each.
    #[test]
    fn overflowing_and_unstable_values_are_refused_in_one_line() {
        for (text, want) in [
            (
                "[lqr]\nq_integral = 1.7e308\n",
                "d.toml: [lqr] q_integral = 1.7e308: too large (allowed [0, 1e8])",
            ),
            (
                "[lqr]\nr = 1e-300\n",
                "d.toml: [lqr] r = 1e-300: too small (allowed [1e-8, 1e8])",
            ),
            (
                "[place]\nintegral_pole = 5.0\n",
                "d.toml: [place] integral_pole = 5: must be < 0 (a stable pole) (allowed [-100000, 0) rad/s)",
            ),
            (
                "[luenberger]\npoles = [[-1e300, 0.0], [-2.0, 0.0], [-3.0, 0.0], [-4.0, 0.0]]\n",
                "d.toml: [luenberger] poles[0][0] = -1e300: too small (allowed [-100000, 0) rad/s)",
            ),
            (
                "[kalman]\nr = [1e300, 1.0]\n",
                "d.toml: [kalman] r[0] = 1e300: too large (allowed (0, 1e8])",
            ),
            (
                "[ekf]\nsubsteps = 1000000000000\n",
                "d.toml: [ekf] substeps = 1000000000000: unbounded work per tick (allowed [1, 1000])",
            ),
        ] {
            assert_eq!(parse(text).unwrap_err().to_string(), want);
        }
    }
}
