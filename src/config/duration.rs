//! [`Millis`]: a configuration duration, written in milliseconds as before
//! and converted in one place.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A duration the file gives in milliseconds (a TOML number, as the `*_ms`
/// keys always were). Read it in the unit the consumer needs
/// ([`Millis::ns`], [`Millis::as_secs_f64`]) instead of converting by hand.
#[derive(Debug, Clone, Copy, Default, PartialEq, PartialOrd, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Millis(f64);

impl Millis {
    /// `ms` milliseconds.
    pub const fn new(ms: f64) -> Self {
        Self(ms)
    }

    /// The value as written [ms] (for range checks and messages).
    pub const fn ms(self) -> f64 {
        self.0
    }

    /// Seconds (`ms · 1e-3`, the product the controller has always used).
    pub fn as_secs_f64(self) -> f64 {
        self.0 * 1e-3
    }

    /// Nanoseconds, rounded to the nearest (0 for a negative or NaN value,
    /// which validation refuses anyway).
    pub fn ns(self) -> u64 {
        (self.0 * 1e6).round() as u64
    }
}

impl From<f64> for Millis {
    fn from(ms: f64) -> Self {
        Self(ms)
    }
}

impl fmt::Display for Millis {
    /// As the number was written, so messages read as before.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.0, f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_same_toml_numbers_and_converts_once() {
        #[derive(Deserialize)]
        struct T {
            a: Millis,
            b: Millis,
        }
        let t: T = toml::from_str("a = 0.7\nb = 5.0").unwrap();
        assert_eq!((t.a.ms(), t.a.ns(), t.b.ns()), (0.7, 700_000, 5_000_000));
        assert_eq!(t.a.as_secs_f64(), 0.7 * 1e-3);
        assert_eq!(t.a.to_string(), "0.7");
    }
}
