//! The refusal of a settings table's values, typed: one key's value ([`KeyError`], the shape
//! `key `vsat`: must be in (0, 15] V, got 16`), a rule over several keys, or a choice between
//! two ways of giving a value ([`TableError`]). The reader that knows the table adds it
//! (`[reference] ...`); the file-level error is `qube_plant::files::SettingsError`.

pub use qube_plant::files::KeyError;
use qube_plant::limits::short;

/// A settings table's value (or a combination of its values) refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TableError {
    /// One key's value.
    #[error(transparent)]
    Key(#[from] KeyError),
    /// A rule the values of several keys break together (`keys `k_e`, `v_limit`: must be > 0`).
    #[error("keys {}: {problem}", quoted(keys))]
    Keys {
        /// The keys as the file spells them.
        keys: &'static [&'static str],
        /// What is wrong with their values.
        problem: &'static str,
    },
    /// Exactly one of two ways of giving a value is to be used.
    #[error("give one of {0} or {1}")]
    OneOf(&'static str, &'static str),
}

/// `` `a`, `b` ``.
fn quoted(keys: &[&str]) -> String {
    keys.iter()
        .map(|k| format!("`{k}`"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `ok` (the caller's test of `v`), else the refusal of `key`: `must be {rule}, got {v}`.
pub fn require(key: &str, v: f64, ok: bool, rule: &str) -> Result<(), KeyError> {
    if ok {
        Ok(())
    } else {
        Err(KeyError::new(
            key,
            format!("must be {rule}, got {}", short(v)),
        ))
    }
}

/// `v` is finite, else the refusal of `key`.
pub fn finite(key: &str, v: f64) -> Result<(), KeyError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(KeyError::new(key, "must be finite"))
    }
}

/// `v` is finite and > 0, else the refusal of `key` naming the value.
pub fn positive(key: &str, v: f64) -> Result<(), KeyError> {
    require(key, v, v > 0.0 && v.is_finite(), "> 0")
}

/// `v` is finite and >= 0, else the refusal of `key` naming the value.
pub fn non_negative(key: &str, v: f64) -> Result<(), KeyError> {
    if v >= 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(KeyError::new(
            key,
            format!("must be >= 0, got {}", short(v)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_keep_the_settings_shape() {
        assert_eq!(
            positive("width_s", 0.0).unwrap_err().to_string(),
            "key `width_s`: must be > 0, got 0"
        );
        assert_eq!(
            non_negative("f0_hz", f64::NAN).unwrap_err().to_string(),
            "key `f0_hz`: must be >= 0, got NaN"
        );
        let e = TableError::Keys {
            keys: &["k_e", "acc_max"],
            problem: "must be > 0",
        };
        assert_eq!(e.to_string(), "keys `k_e`, `acc_max`: must be > 0");
        assert!(finite("t0", 1.0).is_ok() && finite("t0", f64::INFINITY).is_err());
    }
}
