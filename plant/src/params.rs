//! Physical parameters of the QUBE-Servo 2 rotary pendulum (report Table 1 and 2.3.7).
//!
//! All values are SI. Names follow Table 1 of the report so a parameter file reads like the
//! report; the Rust field names therefore keep the report's capitalisation.
#![allow(non_snake_case)]

use crate::limits::{plant as lim, short, Limit, OutOfRange};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Errors from loading, parsing or validating a parameter file (the one settings-file error).
pub type ParamsError = crate::files::SettingsError;

/// Every physical constant of the rig, SI units.
///
/// `Default` is the reading of the report that reproduces its tables (poles of sections 5 and
/// 8, gains of 8 and 9): Table 1 for the geometry and the motor, the simulation-error-method
/// results of 2.3.7 for `Jp`, `Jtot`, `Br`, `Bp`, and `Ks = 2.7e-3` (the printed 2.6e-3 misses
/// the reported slow down-poles by about 2 %).
///
/// Load (here from text; [`Params::load`] reads a file), edit, and linearise upright: the
/// report's open-loop poles (section 8), one of them unstable at +14.757 1/s.
///
/// ```
/// use qube_plant::lti::LinearModel;
/// use qube_plant::{Model, Params};
/// let mut p = Params::from_toml_str(&Params::default().to_toml(), "params.toml".as_ref()).unwrap();
/// assert_eq!(p, Params::default());
/// let up = LinearModel::up(&Model::new(&p)).poles().unwrap();
/// let unstable = up.iter().map(|z| z.re).fold(f64::MIN, f64::max);
/// assert!((unstable - 14.7571).abs() < 1e-3, "{unstable}");
/// // A heavier pendulum (+10 % mp, same Jp) falls faster: its gravity torque grows more
/// // than its pivot inertia.
/// p.mp *= 1.1;
/// let heavier = LinearModel::up(&Model::new(&p)).poles().unwrap();
/// assert!(heavier.iter().map(|z| z.re).fold(f64::MIN, f64::max) > unstable);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {
    /// Rod (horizontal arm) mass \[kg\].
    pub mr: f64,
    /// Pendulum mass \[kg\].
    pub mp: f64,
    /// Length of the horizontal arm, pivot to pendulum joint \[m\].
    pub Lr: f64,
    /// Length of the pendulum \[m\].
    pub Lp: f64,
    /// Arm pivot to arm centre of mass \[m\].
    pub lr: f64,
    /// Pendulum pivot to pendulum centre of mass \[m\].
    pub lp: f64,
    /// Arm moment of inertia about its centre of mass [kg m^2].
    pub Jr: f64,
    /// Pendulum inertia term: the pivot inertia is `mp lp^2 + Jp` [kg m^2] (SEM value, 2.3.7).
    pub Jp: f64,
    /// Motor rotor inertia [kg m^2].
    pub Jm: f64,
    /// Attachment hub inertia [kg m^2].
    pub Jh: f64,
    /// Viscous damping of the arm joint [N m s/rad] (SEM value, 2.3.7).
    pub Br: f64,
    /// Viscous damping of the pendulum joint [N m s/rad] (SEM value, 2.3.7).
    pub Bp: f64,
    /// Torsional stiffness of the encoder cable on theta [N m/rad].
    pub Ks: f64,
    /// Gravitational acceleration [m/s^2].
    pub g: f64,
    /// Static friction torque on theta [N m] (simulator effect, not in the design model).
    pub tau_s: f64,
    /// Motor terminal resistance \[ohm\].
    pub Rm: f64,
    /// Back-EMF constant [V s/rad]; the report's model uses it for the torque too.
    pub Km: f64,
    /// Torque constant [N m/A].
    pub Kt: f64,
    /// Rotor inductance \[H\] (neglected in the model: 5 Lm/Rm << Ts).
    pub Lm: f64,
    /// Saturation voltage \[V\].
    pub Vsat: f64,
    /// Sampling time \[s\].
    pub Ts: f64,
    /// Whole theta-axis inertia with the pendulum down, `mr lr^2 + Jr + Jm + Jh + mp Lr^2`
    /// [kg m^2]. Used as is when given (the SEM identifies it directly); computed when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub Jtot: Option<f64>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            mr: 9.5e-2,
            mp: 2.4e-2,
            Lr: 8.5e-2,
            Lp: 1.29e-1,
            lr: 2.61e-2,
            lp: 6.45e-2,
            Jr: 8.27e-5,
            Jp: 1.6469e-5,
            Jm: 6.34e-6,
            Jh: 9.48e-7,
            Br: 1.9485e-4,
            Bp: 6.8412e-6,
            Ks: 2.7e-3,
            g: 9.81,
            tau_s: 9.6120e-4,
            Rm: 8.4,
            Km: 4.2e-2,
            Kt: 4.2e-2,
            Lm: 1.16e-3,
            Vsat: 10.0,
            Ts: 2e-3,
            Jtot: Some(3.2818e-4),
        }
    }
}

/// The documented default parameter file, as `qube params` prints it.
const DEFAULT_HEADER: &str = "\
# QUBE-Servo 2 parameters, SI units. Names follow Table 1 of the report.
#
# Why each value is what it is:
# - Geometry, masses, Jr, Jm, Jh, g, tau_s, Rm, Km, Kt, Lm, Vsat, Ts: Table 1 of the report.
# - Jp, Jtot, Br, Bp: the simulation-error-method results of section 2.3.7 (more digits than
#   Table 1, which rounds them). The pendulum's pivot inertia is mp*lp^2 + Jp.
# - Jtot: the whole theta-axis inertia with the pendulum down (mr lr^2 + Jr + Jm + Jh + mp Lr^2),
#   identified directly by the SEM; delete the key to compute it from the parts instead.
# - Ks = 2.7e-3 rather than the printed 2.6e-3: with 2.6e-3 the slow down-poles of section 5
#   (-0.5845 +- 2.7734i) are missed by about 2 %; 2.7e-3 reproduces every reported pole.
";

impl Params {
    /// Whole theta-axis inertia at alpha = 0: `Jtot` when given, otherwise the sum of the parts.
    pub fn jtot(&self) -> f64 {
        self.Jtot.unwrap_or(
            self.mr * self.lr * self.lr + self.Jr + self.Jm + self.Jh + self.mp * self.Lr * self.Lr,
        )
    }

    /// Pendulum inertia about its pivot, `mp lp^2 + Jp`.
    pub fn jp_pivot(&self) -> f64 {
        self.mp * self.lp * self.lp + self.Jp
    }

    /// Parse a TOML document; `file` names the source in error messages.
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, ParamsError> {
        let p: Params =
            crate::files::from_toml(text).map_err(|e| ParamsError::parse(file, e.to_string()))?;
        p.validate(file)?;
        Ok(p)
    }

    /// Load and validate a parameter file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ParamsError> {
        let path = path.as_ref();
        let text = crate::files::read_text(path, crate::files::TOML_LIMIT)?;
        Self::from_toml_str(&text, path)
    }

    /// Write as TOML with the explanatory header.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ParamsError> {
        let path = path.as_ref();
        Ok(crate::files::write_file(path, self.to_toml())?)
    }

    /// TOML text with a header explaining the defaults.
    pub fn to_toml(&self) -> String {
        let body = toml::to_string(self).expect("Params always serialises");
        format!("{DEFAULT_HEADER}\n{body}")
    }

    /// Check every value against its physical range ([`Params::limits`]); the error names
    /// the file, the key, the value and the allowed range.
    pub fn validate(&self, file: &Path) -> Result<(), ParamsError> {
        self.check()
            .map_err(|source| ParamsError::invalid(file, source))
    }

    /// [`Params::validate`] without a file: the first key out of its range.
    pub fn check(&self) -> Result<(), OutOfRange> {
        for ((key, v), (_, limit)) in self.fields().into_iter().zip(Self::limits()) {
            limit.check(key, v)?;
        }
        // The mass matrix must be positive definite at alpha = 0 (where it is smallest).
        let h = self.mp * self.lp * self.Lr;
        let det = self.jtot() * self.jp_pivot();
        if det <= h * h {
            return Err(OutOfRange::new(
                "Jtot",
                short(self.jtot()),
                format!(
                    "mass matrix not positive definite: Jtot*(mp lp^2 + Jp) = {} <= (mp lp Lr)^2 = {}",
                    short(det),
                    short(h * h)
                ),
                "Jtot*(mp lp^2 + Jp) > (mp lp Lr)^2",
            ));
        }
        Ok(())
    }

    /// The physical range of every key, in file order (see [`crate::limits::plant`]).
    pub fn limits() -> [(&'static str, Limit); 22] {
        [
            ("mr", lim::MASS),
            ("mp", lim::MASS_POS),
            ("Lr", lim::LENGTH),
            ("Lp", lim::LENGTH),
            ("lr", lim::LENGTH_NONNEG),
            ("lp", lim::LENGTH),
            ("Jr", lim::INERTIA),
            ("Jp", lim::INERTIA),
            ("Jm", lim::INERTIA),
            ("Jh", lim::INERTIA),
            ("Br", lim::DAMPING),
            ("Bp", lim::DAMPING),
            ("Ks", lim::STIFFNESS),
            ("g", lim::GRAVITY),
            ("tau_s", lim::TORQUE),
            ("Rm", lim::RESISTANCE),
            ("Km", lim::MOTOR_CONSTANT),
            ("Kt", lim::MOTOR_CONSTANT.unit("N m/A")),
            ("Lm", lim::INDUCTANCE),
            ("Vsat", lim::VSAT),
            ("Ts", lim::TS),
            ("Jtot", lim::INERTIA_POS),
        ]
    }

    /// Every key and its value, in file order (`Jtot` as used: given or computed).
    pub fn fields(&self) -> [(&'static str, f64); 22] {
        [
            ("mr", self.mr),
            ("mp", self.mp),
            ("Lr", self.Lr),
            ("Lp", self.Lp),
            ("lr", self.lr),
            ("lp", self.lp),
            ("Jr", self.Jr),
            ("Jp", self.Jp),
            ("Jm", self.Jm),
            ("Jh", self.Jh),
            ("Br", self.Br),
            ("Bp", self.Bp),
            ("Ks", self.Ks),
            ("g", self.g),
            ("tau_s", self.tau_s),
            ("Rm", self.Rm),
            ("Km", self.Km),
            ("Kt", self.Kt),
            ("Lm", self.Lm),
            ("Vsat", self.Vsat),
            ("Ts", self.Ts),
            ("Jtot", self.jtot()),
        ]
    }
}

/// A TOML parse error on one line: its location ("TOML parse error at line N, column M") and
/// message. The rendered error spans several lines with a source excerpt; every config file of
/// the project (params, design, problem, scenario) reports through this.
pub fn toml_error_line(e: &toml::de::Error) -> String {
    let msg = crate::files::one_line(e.message());
    match e.span() {
        Some(_) => {
            let full = e.to_string();
            // The first line of the rendered error carries "line N, column M".
            let loc = full
                .lines()
                .next()
                .unwrap_or("")
                .trim()
                .trim_end_matches(':');
            if loc.is_empty() {
                msg
            } else {
                format!("{loc}: {msg}")
            }
        }
        None => msg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Params, ParamsError> {
        Params::from_toml_str(text, Path::new("p.toml"))
    }

    #[test]
    fn default_round_trips_through_toml() {
        let p = Params::default();
        let back = parse(&p.to_toml()).unwrap();
        assert_eq!(p, back);
    }

    #[test]
    fn jtot_computed_when_absent() {
        let p = Params {
            Jtot: None,
            ..Params::default()
        };
        let sum = p.mr * p.lr * p.lr + p.Jr + p.Jm + p.Jh + p.mp * p.Lr * p.Lr;
        assert_eq!(p.jtot(), sum);
        let text = p.to_toml();
        assert!(!text.contains("Jtot ="));
        assert_eq!(parse(&text).unwrap().jtot(), sum);
    }

    #[test]
    fn unknown_key_is_named() {
        let text = Params::default().to_toml() + "\nfoo = 1.0\n";
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("p.toml") && e.contains("foo"), "{e}");
        assert!(!e.contains('\n'), "{e}");
    }

    #[test]
    fn missing_key_is_named() {
        let text: String = Params::default()
            .to_toml()
            .lines()
            .filter(|l| !l.starts_with("Bp ="))
            .map(|l| format!("{l}\n"))
            .collect();
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("p.toml") && e.contains("Bp"), "{e}");
    }

    #[test]
    fn nonpositive_and_nonfinite_are_rejected() {
        let text = Params::default()
            .to_toml()
            .replace("mp = 0.024", "mp = -0.024");
        let e = parse(&text).unwrap_err().to_string();
        assert_eq!(e, "p.toml: mp = -0.024: must be > 0 (allowed (0, 10] kg)");
        let text = Params::default()
            .to_toml()
            .replace("Br = 0.00019485", "Br = nan");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("Br = NaN: not a number"), "{e}");
        let text = Params::default().to_toml().replace("Jp = ", "Jp = \"x\" #");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("Jp") || e.contains("line"), "{e}");
    }

    /// The cases of issue 15 that were accepted (or hung `qube linearize`): each refused with
    /// its key, its value in short form and the allowed range.
    #[test]
    fn out_of_range_values_of_issue_15_are_refused() {
        for (key, value, shown, problem) in [
            ("Km", "1e300", "1e300", "too large"),
            (
                "Vsat",
                "100.0",
                "100",
                "above the QUBE-Servo 2 driver's 15 V",
            ),
            ("Ts", "1e-300", "1e-300", "too small"),
            ("Ts", "1e300", "1e300", "too slow to control the pendulum"),
            ("mp", "1e300", "1e300", "too large"),
            ("Rm", "1e-300", "1e-300", "too small"),
            ("g", "1e10", "1e10", "too large"),
            ("Br", "-1.0", "-1", "must be >= 0"),
            ("Jtot", "1e300", "1e300", "too large"),
        ] {
            let text: String = Params::default()
                .to_toml()
                .lines()
                .map(|l| {
                    if l.starts_with(&format!("{key} =")) {
                        format!("{key} = {value}\n")
                    } else {
                        format!("{l}\n")
                    }
                })
                .collect();
            let e = parse(&text).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("p.toml: {key} = {shown}: {problem} (allowed ")),
                "{e}"
            );
            assert!(!e.contains('\n') && e.len() < 200, "{e}");
        }
    }

    mod props {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(256))]

            /// Any finite in-range value of one key builds (the others at their defaults),
            /// unless it breaks the mass matrix, which is then the named problem.
            #[test]
            fn any_in_range_value_builds(i in 0usize..22, t in 0.0..=1.0f64) {
                let (key, limit) = Params::limits()[i];
                // Log-uniform inside the range (most limits span decades).
                let (lo, hi) = (limit.lo().max(limit.hi() * 1e-12), limit.hi());
                let v = (lo.ln() + t * (hi.ln() - lo.ln())).exp().clamp(limit.lo(), hi);
                prop_assume!(limit.contains(v));
                let mut p = Params::default();
                set(&mut p, key, v);
                match p.check() {
                    Ok(()) => {}
                    Err(e) => prop_assert!(e.key == "Jtot" && e.problem.contains("mass matrix"), "{e}"),
                }
            }

            /// Any out-of-range value of any key is refused with that key in the message.
            #[test]
            fn any_out_of_range_value_is_refused_by_name(i in 0usize..21, v in any::<f64>()) {
                let (key, limit) = Params::limits()[i];
                prop_assume!(!limit.contains(v));
                let mut p = Params::default();
                set(&mut p, key, v);
                let e = p.check().unwrap_err();
                prop_assert_eq!(e.key.as_str(), key);
                let prefix = format!("{key} = ");
                prop_assert!(e.to_string().starts_with(&prefix));
            }

            /// No f64 in any key panics the reader, the model or the linearisation.
            #[test]
            fn no_value_panics(i in 0usize..22, v in any::<f64>()) {
                let (key, _) = Params::limits()[i];
                let mut text = String::new();
                for (k, x) in Params::default().fields() {
                    let x = if k == key { v } else { x };
                    let shown = if x.is_nan() { "nan".to_string() } else if x.is_infinite() {
                        if x > 0.0 { "inf".into() } else { "-inf".into() }
                    } else { format!("{x:e}") };
                    text.push_str(&format!("{k} = {shown}\n"));
                }
                if let Ok(p) = parse(&text) {
                    let lm = crate::lti::LinearModel::up(&crate::Model::new(&p));
                    prop_assert!(lm.poles().is_ok());
                }
            }
        }

        fn set(p: &mut Params, key: &str, v: f64) {
            match key {
                "mr" => p.mr = v,
                "mp" => p.mp = v,
                "Lr" => p.Lr = v,
                "Lp" => p.Lp = v,
                "lr" => p.lr = v,
                "lp" => p.lp = v,
                "Jr" => p.Jr = v,
                "Jp" => p.Jp = v,
                "Jm" => p.Jm = v,
                "Jh" => p.Jh = v,
                "Br" => p.Br = v,
                "Bp" => p.Bp = v,
                "Ks" => p.Ks = v,
                "g" => p.g = v,
                "tau_s" => p.tau_s = v,
                "Rm" => p.Rm = v,
                "Km" => p.Km = v,
                "Kt" => p.Kt = v,
                "Lm" => p.Lm = v,
                "Vsat" => p.Vsat = v,
                "Ts" => p.Ts = v,
                "Jtot" => p.Jtot = Some(v),
                _ => unreachable!("{key}"),
            }
        }
    }
}
