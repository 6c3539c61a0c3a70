//! One validation layer for every number a file or a flag carries: each key has a documented
//! physical or resource range ([`Limit`]), checked when the settings are built, before any
//! work. A refusal is one typed [`OutOfRange`] that names the key, the value in short form
//! (`1e300`, not 300 digits) and the allowed range; the reader that found it adds the table
//! ([`OutOfRange::in_table`]) and its file, so the user reads one line:
//!
//! ```text
//! p.toml: Vsat = 100: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)
//! s.toml: [controller.swingup.settings] vsat = 1e9: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)
//! ```
//!
//! Ranges come in two kinds, and each [`Limit`] says which in its reason:
//! - **physical**: what the QUBE-Servo 2 can do ([`hardware`]: the driver's 15 V, the arm's
//!   travel) or what a tabletop rotary pendulum can be (masses, lengths, inertias, generous
//!   by orders of magnitude around the report's values);
//! - **resource**: what keeps the work bounded (horizons, intervals, substeps, ticks,
//!   threads, iterations): beyond these a run would allocate or compute for hours.

use std::fmt;

/// Hardware facts of the QUBE-Servo 2 that bound settings (`QUBE_HARDWARE.md` sections 0
/// and 2): no voltage setting may exceed what the driver can apply, no arm bound what the arm
/// can travel.
pub mod hardware {
    /// The driver's analog-output range, ±15 V: the hard ceiling of every voltage setting
    /// (`QUBE_HARDWARE.md` §0 "Motor command", §2 "Voltage clamp", \[P\] QS3-MAN / \[S\] SYSML).
    pub const V_MAX: f64 = 15.0;
    /// Quanser's recommended range and the report's bound, the default of every limit.
    pub const V_RECOMMENDED: f64 = 10.0;
    /// The arm cannot travel further than half a turn from centre (the end stops are at
    /// about ±110–150°, `QUBE_HARDWARE.md` §2 "Arm travel"): the ceiling of arm bounds and
    /// trip angles \[deg\].
    pub const THETA_MAX_DEG: f64 = 180.0;
    /// The fastest loop the hardware serves: Quanser's examples run the USB task at 1 kHz;
    /// 10 kHz leaves a decade of margin \[s\].
    pub const TS_MIN: f64 = 1e-4;
    /// The slowest sample time that still controls the pendulum (its upright pole is at
    /// about 12 rad/s) \[s\].
    pub const TS_MAX: f64 = 0.1;
}

/// Resource bounds shared by several readers.
pub mod work {
    /// Ticks of one run (duration / Ts): the loop preallocates its per-tick records, so this
    /// bounds the memory of a run (24 h at 2 ms is 4.32e7).
    pub const MAX_TICKS: f64 = 5e7;
    /// Worker threads of any parallel command (a campaign, a multi-start): more threads than
    /// this is a typo, not a machine.
    pub const MAX_THREADS: f64 = 1024.0;
    /// Iterations of any iterative solver setting.
    pub const MAX_ITER: f64 = 1e6;
}

/// A value outside its documented range: the key, the value in short form, the problem and
/// the allowed range. `table` is the TOML table it was found in, added by the reader.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct OutOfRange {
    /// The table path (`controller.swingup.settings`), empty at the top level or for a flag.
    pub table: String,
    /// The key (`vsat`, `q[2]`, `--threads`).
    pub key: String,
    /// The value as the user wrote it, in short form ([`short`]).
    pub value: String,
    /// What is wrong (`must be > 0`, `above the QUBE-Servo 2 driver's 15 V`).
    pub problem: String,
    /// The allowed range, with its unit (`(0, 15] V`).
    pub allowed: String,
}

impl fmt::Display for OutOfRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if !self.table.is_empty() {
            write!(f, "[{}] ", self.table)?;
        }
        write!(
            f,
            "{} = {}: {} (allowed {})",
            self.key, self.value, self.problem, self.allowed
        )
    }
}

impl OutOfRange {
    /// A refusal that is not a range (a relation between keys, a wrong count): `allowed`
    /// says what would be accepted.
    pub fn new(
        key: impl Into<String>,
        value: impl Into<String>,
        problem: impl Into<String>,
        allowed: impl Into<String>,
    ) -> Self {
        Self {
            table: String::new(),
            key: key.into(),
            value: value.into(),
            problem: problem.into(),
            allowed: allowed.into(),
        }
    }

    /// The same refusal found inside `table` (nested readers prepend their table:
    /// `in_table("controller.swingup")` on a `settings` error gives
    /// `controller.swingup.settings`).
    pub fn in_table(mut self, table: &str) -> Self {
        if !table.is_empty() {
            self.table = if self.table.is_empty() {
                table.to_string()
            } else {
                format!("{table}.{}", self.table)
            };
        }
        self
    }

    /// The same refusal under a key prefix (`mismatch` + `Jp` = `mismatch.Jp`), for dotted
    /// keys of inline tables.
    pub fn under_key(mut self, prefix: &str) -> Self {
        self.key = format!("{prefix}.{}", self.key);
        self
    }
}

/// A number in short form: `1e300` rather than 300 digits, `0.002` as written, `inf`, `NaN`.
/// Plain decimal between 1e-4 and 1e7, otherwise scientific; both are Rust's shortest
/// round-trip forms, so the value printed is the value read.
pub fn short(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-4..1e7).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A closed, open or half-open interval of allowed values with its unit and the reason for
/// its bounds. `const` so each reader keeps its table of limits next to its keys.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    lo: f64,
    hi: f64,
    lo_open: bool,
    hi_open: bool,
    unit: &'static str,
    /// Why the upper bound is where it is (shown when a value exceeds it).
    why_hi: &'static str,
}

impl Limit {
    /// `[lo, hi]`.
    pub const fn closed(lo: f64, hi: f64) -> Self {
        Self {
            lo,
            hi,
            lo_open: false,
            hi_open: false,
            unit: "",
            why_hi: "",
        }
    }

    /// `(lo, hi]`: strictly above `lo` (a positive quantity: `Limit::above(0.0, hi)`).
    pub const fn above(lo: f64, hi: f64) -> Self {
        Self {
            lo_open: true,
            ..Self::closed(lo, hi)
        }
    }

    /// `[lo, hi)`.
    pub const fn below(lo: f64, hi: f64) -> Self {
        Self {
            hi_open: true,
            ..Self::closed(lo, hi)
        }
    }

    /// `(lo, hi)`.
    pub const fn open(lo: f64, hi: f64) -> Self {
        Self {
            lo_open: true,
            hi_open: true,
            ..Self::closed(lo, hi)
        }
    }

    /// The unit printed after the range (`V`, `s`, `kg m^2`).
    pub const fn unit(self, unit: &'static str) -> Self {
        Self { unit, ..self }
    }

    /// Why the upper bound is there, printed as the problem when a value exceeds it
    /// (`above the QUBE-Servo 2 driver's 15 V`).
    pub const fn why(self, why_hi: &'static str) -> Self {
        Self { why_hi, ..self }
    }

    /// The lower bound.
    pub const fn lo(&self) -> f64 {
        self.lo
    }

    /// The upper bound.
    pub const fn hi(&self) -> f64 {
        self.hi
    }

    /// True when `v` is allowed.
    pub fn contains(&self, v: f64) -> bool {
        let above_lo = if self.lo_open {
            v > self.lo
        } else {
            v >= self.lo
        };
        let below_hi = if self.hi_open {
            v < self.hi
        } else {
            v <= self.hi
        };
        v.is_finite() && above_lo && below_hi
    }

    /// The range as printed: `(0, 15] V`, integers without a decimal point.
    pub fn allowed(&self) -> String {
        let b = |v: f64| {
            if v.fract() == 0.0 && v.abs() < 1e7 {
                format!("{}", v as i64)
            } else {
                short(v)
            }
        };
        let mut s = format!(
            "{}{}, {}{}",
            if self.lo_open { '(' } else { '[' },
            b(self.lo),
            b(self.hi),
            if self.hi_open { ')' } else { ']' }
        );
        if !self.unit.is_empty() {
            s.push(' ');
            s.push_str(self.unit);
        }
        s
    }

    fn problem(&self, v: f64) -> String {
        if v.is_nan() {
            return "not a number".into();
        }
        if v.is_infinite() {
            return "must be finite".into();
        }
        let low = if self.lo_open {
            v <= self.lo
        } else {
            v < self.lo
        };
        if low {
            return match (self.lo == 0.0, self.lo_open) {
                (true, true) => "must be > 0".into(),
                (true, false) => "must be >= 0".into(),
                _ => "too small".into(),
            };
        }
        if self.why_hi.is_empty() {
            "too large".into()
        } else {
            self.why_hi.into()
        }
    }

    /// `v` if allowed, else the refusal naming `key`.
    pub fn check(&self, key: &str, v: f64) -> Result<f64, OutOfRange> {
        if self.contains(v) {
            Ok(v)
        } else {
            Err(OutOfRange::new(
                key,
                short(v),
                self.problem(v),
                self.allowed(),
            ))
        }
    }

    /// An optional key: absent is fine.
    pub fn check_opt(&self, key: &str, v: Option<f64>) -> Result<Option<f64>, OutOfRange> {
        match v {
            Some(v) => self.check(key, v).map(Some),
            None => Ok(None),
        }
    }

    /// Every entry of an array key, named `key[i]`.
    pub fn check_each(&self, key: &str, v: &[f64]) -> Result<(), OutOfRange> {
        for (i, x) in v.iter().enumerate() {
            if !self.contains(*x) {
                return self.check(&format!("{key}[{i}]"), *x).map(|_| ());
            }
        }
        Ok(())
    }

    /// An integer key (counts, sizes); exact below 2^53, which every limit here is.
    pub fn check_int<T>(&self, key: &str, v: T) -> Result<T, OutOfRange>
    where
        T: Copy + Into<IntValue>,
    {
        let f = v.into().0;
        if self.contains(f) {
            Ok(v)
        } else {
            let shown = v.into().1.to_string();
            Err(OutOfRange::new(key, shown, self.problem(f), self.allowed()))
        }
    }
}

/// An integer as checked by [`Limit::check_int`]: its value as f64 and exactly (so a huge
/// `u64` is printed exactly, not rounded). Heap-free: it is only printed when refused, so a
/// check of valid settings on the loop thread (a live retune) allocates nothing.
#[doc(hidden)]
pub struct IntValue(f64, i128);

macro_rules! int_value {
    ($($t:ty),*) => {$(
        impl From<$t> for IntValue {
            fn from(v: $t) -> Self {
                IntValue(v as f64, v as i128)
            }
        }
    )*};
}
int_value!(u8, u16, u32, u64, usize, i32, i64);

/// Physical ranges of the plant's parameters (SI units): the QUBE-Servo 2 and any tabletop
/// rotary pendulum, generous by orders of magnitude around the report's values, so a unit
/// typo (grams for kilograms, mm for m) or a nonsense number is refused while every real rig
/// and every identification experiment (the motor alone, a nearly massless pendulum) fits.
pub mod plant {
    use super::{hardware, Limit};
    /// Masses \[kg\] (the report: 0.095, 0.024).
    pub const MASS: Limit = Limit::closed(0.0, 10.0).unit("kg");
    /// The pendulum's mass must be positive \[kg\].
    pub const MASS_POS: Limit = Limit::above(0.0, 10.0).unit("kg");
    /// Link lengths \[m\] (the report: 0.085, 0.129).
    pub const LENGTH: Limit = Limit::above(0.0, 2.0).unit("m");
    /// Centre-of-mass distances \[m\]; the arm's may be 0.
    pub const LENGTH_NONNEG: Limit = Limit::closed(0.0, 2.0).unit("m");
    /// Inertias [kg m^2] (the report: 1e-6 .. 3e-4).
    pub const INERTIA: Limit = Limit::closed(0.0, 1.0).unit("kg m^2");
    /// The whole theta-axis inertia must be positive [kg m^2].
    pub const INERTIA_POS: Limit = Limit::above(0.0, 1.0).unit("kg m^2");
    /// Viscous damping [N m s/rad] (the report: 1.9e-4, 6.8e-6).
    pub const DAMPING: Limit = Limit::closed(0.0, 10.0).unit("N m s/rad");
    /// Cable stiffness [N m/rad] (the report: 2.7e-3).
    pub const STIFFNESS: Limit = Limit::closed(0.0, 100.0).unit("N m/rad");
    /// Gravity [m/s^2]: anywhere a lab can be, from the Moon to Jupiter.
    pub const GRAVITY: Limit = Limit::closed(1.0, 30.0).unit("m/s^2");
    /// Static friction torque [N m] (the report: 9.6e-4).
    pub const TORQUE: Limit = Limit::closed(0.0, 10.0).unit("N m");
    /// Motor resistance \[ohm\] (the report: 8.4).
    pub const RESISTANCE: Limit = Limit::closed(0.01, 1000.0).unit("ohm");
    /// Motor constants [V s/rad], [N m/A] (the report: 0.042).
    pub const MOTOR_CONSTANT: Limit = Limit::closed(1e-4, 10.0).unit("V s/rad");
    /// Rotor inductance \[H\] (the report: 1.16e-3).
    pub const INDUCTANCE: Limit = Limit::closed(0.0, 1.0).unit("H");
    /// Saturation voltage \[V\]: no more than the driver applies.
    pub const VSAT: Limit = Limit::above(0.0, hardware::V_MAX)
        .unit("V")
        .why("above the QUBE-Servo 2 driver's 15 V");
    /// Sample time \[s\].
    pub const TS: Limit = Limit::closed(hardware::TS_MIN, hardware::TS_MAX)
        .unit("s")
        .why("too slow to control the pendulum");
}

/// Ranges shared by controller and solver settings.
pub mod common {
    use super::{hardware, work, Limit};
    /// A voltage bound or limit \[V\].
    pub const VOLTAGE: Limit = Limit::above(0.0, hardware::V_MAX)
        .unit("V")
        .why("above the QUBE-Servo 2 driver's 15 V");
    /// An arm bound or trip angle \[deg\].
    pub const THETA_DEG: Limit = Limit::above(0.0, hardware::THETA_MAX_DEG)
        .unit("deg")
        .why("beyond the arm's half-turn travel");
    /// An arm bound \[rad\].
    pub const THETA_RAD: Limit = Limit::above(0.0, std::f64::consts::PI)
        .unit("rad")
        .why("beyond the arm's half-turn travel");
    /// A quadratic weight (a diagonal entry of Q, a slack weight). 1e8 keeps the Riccati
    /// and Hamiltonian computations well inside double precision.
    pub const WEIGHT: Limit = Limit::closed(0.0, 1e8);
    /// A weight that must be positive (R).
    pub const WEIGHT_POS: Limit = Limit::closed(1e-8, 1e8);
    /// A duration of a run or a signal's time \[s\].
    pub const TIME: Limit = Limit::closed(0.0, 86_400.0).unit("s");
    /// A frequency \[Hz\] (10 kHz: beyond any sample rate of the rig).
    pub const FREQ_HZ: Limit = Limit::above(0.0, 1e4).unit("Hz");
    /// A rate [rad/s] (the motor's no-load speed is ~570 rad/s).
    pub const RATE: Limit = Limit::above(0.0, 1e4).unit("rad/s");
    /// Worker threads.
    pub const THREADS: Limit =
        Limit::closed(1.0, work::MAX_THREADS).why("more threads than any machine");
    /// Solver iterations.
    pub const ITERATIONS: Limit = Limit::closed(1.0, work::MAX_ITER).why("unbounded work");
    /// A relative or absolute solver tolerance: below 1e-14 is below double precision.
    pub const TOLERANCE: Limit = Limit::closed(1e-14, 1.0).why("too loose to mean converged");
    /// A probability.
    pub const PROBABILITY: Limit = Limit::closed(0.0, 1.0);
    /// A multiplicative factor on a parameter (mismatch, scale): at most a decade either way
    /// is physical; 1e-9 allows "remove this effect" (the motor-alone experiment sets
    /// `Ks = 1e-9`).
    pub const FACTOR: Limit = Limit::closed(1e-9, 10.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_form_is_short_and_exact() {
        assert_eq!(short(1e300), "1e300");
        assert_eq!(short(1.7e308), "1.7e308");
        assert_eq!(short(1e-300), "1e-300");
        assert_eq!(short(0.002), "0.002");
        assert_eq!(short(100.0), "100");
        assert_eq!(short(-27.5), "-27.5");
        assert_eq!(short(f64::INFINITY), "inf");
        assert_eq!(short(f64::NAN), "NaN");
        assert_eq!(short(0.0), "0");
        for v in [
            1e300,
            2.7e-3,
            123456789.0,
            -1e-7,
            f64::MAX,
            f64::MIN_POSITIVE,
        ] {
            assert_eq!(short(v).parse::<f64>().unwrap(), v);
        }
    }

    #[test]
    fn refusal_names_key_value_and_range() {
        let e = plant::VSAT.check("Vsat", 100.0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "Vsat = 100: above the QUBE-Servo 2 driver's 15 V (allowed (0, 15] V)"
        );
        let e = common::VOLTAGE
            .check("vsat", 1e9)
            .unwrap_err()
            .in_table("settings")
            .in_table("controller.swingup");
        assert!(
            e.to_string()
                .starts_with("[controller.swingup.settings] vsat = 1e9: above"),
            "{e}"
        );
        let e = plant::MASS_POS.check("mp", -1.0).unwrap_err();
        assert_eq!(e.problem, "must be > 0");
        let e = plant::TS.check("Ts", 1e-300).unwrap_err();
        assert_eq!(e.value, "1e-300");
        assert_eq!(e.problem, "too small");
        assert!(plant::TS.check("Ts", f64::NAN).is_err());
        assert!(plant::TS.check("Ts", 2e-3).is_ok());
        let e = common::THREADS
            .check_int("--threads", 100_000usize)
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "--threads = 100000: more threads than any machine (allowed [1, 1024])"
        );
        let e = common::WEIGHT.check_each("q", &[1.0, -2.0]).unwrap_err();
        assert_eq!(e.key, "q[1]");
    }

    #[test]
    fn bounds_are_inclusive_or_not_as_declared() {
        assert!(Limit::above(0.0, 1.0).check("k", 0.0).is_err());
        assert!(Limit::closed(0.0, 1.0).check("k", 0.0).is_ok());
        assert!(Limit::below(0.0, 1.0).check("k", 1.0).is_err());
        assert!(Limit::open(0.0, 1.0).check("k", 1.0).is_err());
        assert_eq!(Limit::below(0.0, 1.0).allowed(), "[0, 1)");
        assert_eq!(Limit::closed(1e-14, 1.0).allowed(), "[1e-14, 1]");
    }
}
