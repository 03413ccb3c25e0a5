//! The extra tensors sent with each observation (e.g. the oracle's `goal`): fixed values, a schedule
//! of changes over the run, and changes made at run time through a session handle.
//!
//! The values for an observation are chosen by its capture time: the base values, overlaid by every
//! scheduled change at or before `t_obs`, overlaid by the run-time overrides.

use std::collections::BTreeMap;
use std::time::Duration;

/// Named extra tensors, flattened row-major.
pub type Extras = BTreeMap<String, Vec<f32>>;

/// One scheduled change of extras.
#[derive(Debug, Clone, PartialEq)]
pub struct ScheduledExtras {
    /// When it takes effect, since the run's start.
    pub at: Duration,
    /// The extras it sets (the others keep their values).
    pub values: Extras,
}

/// Base values plus scheduled changes, sorted by time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExtrasSchedule {
    base: Extras,
    changes: Vec<ScheduledExtras>,
}

impl ExtrasSchedule {
    /// A schedule from base values and changes in any order.
    pub fn new(base: Extras, mut changes: Vec<ScheduledExtras>) -> Self {
        changes.sort_by_key(|c| c.at);
        Self { base, changes }
    }

    /// The base values.
    pub fn base(&self) -> &Extras {
        &self.base
    }

    /// The scheduled changes, by time.
    pub fn changes(&self) -> &[ScheduledExtras] {
        &self.changes
    }

    /// The extras in force at `t`, with `overrides` on top.
    pub fn at(&self, t: Duration, overrides: &Extras) -> Extras {
        let mut out = self.base.clone();
        for change in self.changes.iter().take_while(|c| c.at <= t) {
            for (k, v) in &change.values {
                out.insert(k.clone(), v.clone());
            }
        }
        for (k, v) in overrides {
            out.insert(k.clone(), v.clone());
        }
        out
    }

    /// Every distinct set of extras the schedule can produce without overrides (for validation).
    pub fn all_states(&self) -> Vec<Extras> {
        let mut states = vec![self.at(Duration::ZERO, &Extras::new())];
        for change in &self.changes {
            states.push(self.at(change.at, &Extras::new()));
        }
        states
    }
}

/// Parses `V,V,...` into floats.
///
/// # Errors
/// A message naming the value that is not a finite number.
pub fn parse_values(text: &str) -> Result<Vec<f32>, String> {
    text.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| match s.parse::<f32>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!("`{s}` is not a finite number")),
        })
        .collect()
}

/// Parses `NAME=V,V,...`.
///
/// # Errors
/// A message if there is no `=`, the name is empty, or a value is not a number.
pub fn parse_named(text: &str) -> Result<(String, Vec<f32>), String> {
    let (name, values) = text
        .split_once('=')
        .ok_or_else(|| format!("`{text}` is not NAME=V,V,..."))?;
    let name = name.trim();
    if name.is_empty() {
        return Err(format!("`{text}` has an empty name"));
    }
    Ok((name.to_owned(), parse_values(values)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn goal(v: f32) -> Extras {
        Extras::from([("goal".to_owned(), vec![v; 2])])
    }

    #[test]
    fn schedule_applies_changes_by_capture_time_and_overrides_win() {
        let s = ExtrasSchedule::new(
            goal(0.0),
            vec![
                ScheduledExtras {
                    at: Duration::from_secs(6),
                    values: goal(2.0),
                },
                ScheduledExtras {
                    at: Duration::from_secs(3),
                    values: goal(1.0),
                },
            ],
        );
        assert_eq!(s.at(Duration::from_millis(2999), &Extras::new()), goal(0.0));
        assert_eq!(s.at(Duration::from_secs(3), &Extras::new()), goal(1.0));
        assert_eq!(s.at(Duration::from_secs(60), &Extras::new()), goal(2.0));
        assert_eq!(s.at(Duration::from_secs(4), &goal(9.0)), goal(9.0));
        assert_eq!(s.all_states(), vec![goal(0.0), goal(1.0), goal(2.0)]);
    }

    #[test]
    fn parses_values_and_named_values() {
        assert_eq!(parse_values("0.1, -2,3e-1").unwrap(), vec![0.1, -2.0, 0.3]);
        assert!(parse_values("1,x").is_err());
        assert!(parse_values("1,inf").is_err());
        assert_eq!(
            parse_named("goal=1,2").unwrap(),
            ("goal".to_owned(), vec![1.0, 2.0])
        );
        assert!(parse_named("goal").is_err());
        assert!(parse_named("=1").is_err());
    }
}
