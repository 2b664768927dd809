//! [`Violation`] and [`Checker`]: the one vocabulary every configuration
//! section reports a refused value in.
//!
//! Each section checks its own keys in its own scope
//! (`c.scope("drive.cia402").range("cycle_us", v, 100..=100_000, "…")`);
//! [`crate::config`] runs them in file order and attaches the file position
//! of the first violation.

use crate::control::stability::Instability;
use std::fmt;
use std::ops::RangeInclusive;

/// A value outside what its key allows.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}` = {value} is invalid: must be {allowed}")]
pub struct Violation {
    /// Dotted key, e.g. `drive.cia402.node_ids[1]`.
    pub key: String,
    /// The rejected value as text.
    pub value: String,
    /// What is allowed, in words.
    pub allowed: &'static str,
    /// A controller object that is unstable instead of a range: the object
    /// and why ([`crate::config::ConfigError::Unstable`]).
    pub(crate) unstable: Option<Box<(String, Instability)>>,
}

impl Violation {
    /// `key` (full dotted) = `value` is not `allowed`.
    pub fn new(key: impl Into<String>, value: impl fmt::Display, allowed: &'static str) -> Self {
        Self {
            key: key.into(),
            value: value.to_string(),
            allowed,
            unstable: None,
        }
    }
}

/// A rule a number must satisfy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// Finite and > 0.
    Positive,
    /// Finite and >= 0.
    NonNegative,
    /// Finite and < 0.
    Negative,
    /// Finite, any sign.
    Finite,
}

impl Rule {
    /// Whether `v` satisfies the rule.
    pub fn holds(self, v: f64) -> bool {
        match self {
            Rule::Positive => v.is_finite() && v > 0.0,
            Rule::NonNegative => v.is_finite() && v >= 0.0,
            Rule::Negative => v.is_finite() && v < 0.0,
            Rule::Finite => v.is_finite(),
        }
    }

    /// The rule in words, as [`Violation::allowed`].
    pub fn text(self) -> &'static str {
        match self {
            Rule::Positive => "a finite number > 0",
            Rule::NonNegative => "a finite number >= 0",
            Rule::Negative => "a finite number < 0",
            Rule::Finite => "a finite number",
        }
    }
}

/// Collects the violations of a whole configuration, in check order.
#[derive(Debug, Default)]
pub struct Checker {
    errors: Vec<Violation>,
}

impl Checker {
    /// No violations yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Checks keys below `prefix` (`""`: keys are taken as written).
    pub fn scope(&mut self, prefix: &str) -> Scope<'_> {
        Scope {
            c: self,
            prefix: prefix.to_string(),
        }
    }

    /// Every violation, in check order.
    pub fn into_violations(self) -> Vec<Violation> {
        self.errors
    }

    /// The first violation, if any (a section's own `validate`).
    pub fn first(self) -> Result<(), Violation> {
        match self.errors.into_iter().next() {
            None => Ok(()),
            Some(v) => Err(v),
        }
    }

    pub(crate) fn push(&mut self, v: Violation) {
        self.errors.push(v);
    }
}

/// The checks of one section: every key is reported as `prefix.key`.
#[derive(Debug)]
pub struct Scope<'a> {
    c: &'a mut Checker,
    prefix: String,
}

impl Scope<'_> {
    /// The scope `prefix.sub` (a nested table).
    pub fn scope(&mut self, sub: &str) -> Scope<'_> {
        let prefix = self.key(sub);
        Scope { c: self.c, prefix }
    }

    /// The full dotted key of `key` in this scope.
    pub fn key(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    /// Whether any violation has been found so far (in any scope).
    pub fn failed(&self) -> bool {
        !self.c.errors.is_empty()
    }

    /// Reports `key` = `value` as not `allowed`.
    pub fn fail(&mut self, key: &str, value: impl fmt::Display, allowed: &'static str) {
        let key = self.key(key);
        self.c.push(Violation::new(key, value, allowed));
    }

    /// Reports `key` unless `ok`.
    pub fn require(
        &mut self,
        ok: bool,
        key: &str,
        value: impl fmt::Display,
        allowed: &'static str,
    ) {
        if !ok {
            self.fail(key, value, allowed);
        }
    }

    /// `v` satisfies `rule`.
    pub fn num(&mut self, key: &str, v: f64, rule: Rule) {
        self.require(rule.holds(v), key, v, rule.text());
    }

    /// Each `(key, value, rule)` in order: a section's table of plain keys.
    pub fn nums(&mut self, checks: &[(&str, f64, Rule)]) {
        for &(key, v, rule) in checks {
            self.num(key, v, rule);
        }
    }

    /// Finite and > 0.
    pub fn positive(&mut self, key: &str, v: f64) {
        self.num(key, v, Rule::Positive);
    }

    /// Finite and >= 0.
    pub fn non_negative(&mut self, key: &str, v: f64) {
        self.num(key, v, Rule::NonNegative);
    }

    /// Finite.
    pub fn finite(&mut self, key: &str, v: f64) {
        self.num(key, v, Rule::Finite);
    }

    /// Both elements satisfy `rule`; reported as `key[i]`.
    pub fn pair(&mut self, key: &str, v: [f64; 2], rule: Rule) {
        for (i, x) in v.iter().enumerate() {
            self.require(rule.holds(*x), &format!("{key}[{i}]"), *x, rule.text());
        }
    }

    /// `v` within `range` (NaN never is).
    pub fn range<T: PartialOrd + fmt::Display>(
        &mut self,
        key: &str,
        v: T,
        range: RangeInclusive<T>,
        allowed: &'static str,
    ) {
        let ok = range.contains(&v);
        self.require(ok, key, v, allowed);
    }

    /// An unstable controller object, named by `key` = `value`.
    pub(crate) fn unstable(&mut self, key: &str, value: f64, object: String, why: Instability) {
        let key = self.key(key);
        self.c.push(Violation {
            key,
            value: value.to_string(),
            allowed: "",
            unstable: Some(Box::new((object, why))),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_prefix_their_keys_and_keep_the_order() {
        let mut c = Checker::new();
        c.scope("drive")
            .scope("cia402")
            .range("cycle_us", 5u32, 100..=100_000, "100..=100000");
        c.scope("").positive("control.period", -1.0);
        c.scope("can").require(true, "base_id", 0, "never");
        let v = c.into_violations();
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].key, "drive.cia402.cycle_us");
        assert_eq!(
            v[0].to_string(),
            "`drive.cia402.cycle_us` = 5 is invalid: must be 100..=100000"
        );
        assert_eq!(
            (v[1].key.as_str(), v[1].allowed),
            ("control.period", "a finite number > 0")
        );
    }

    #[test]
    fn nan_is_in_no_range_and_breaks_every_rule() {
        let mut c = Checker::new();
        let mut s = c.scope("x");
        s.range("a", f64::NAN, 0.0..=1.0, "0..=1");
        for r in [
            Rule::Positive,
            Rule::NonNegative,
            Rule::Negative,
            Rule::Finite,
        ] {
            s.num("b", f64::NAN, r);
        }
        assert_eq!(c.into_violations().len(), 5);
    }
}
