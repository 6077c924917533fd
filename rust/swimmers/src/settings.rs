//! Every physics and task parameter by its name, in one table: what a front end (the Python
//! binding) reads and writes them through, so that the names, their order and the defaults
//! are written once, here and in the parameter structs.

use crate::error::SwimmerError;
use crate::params::{Integrator, Mobility, SwimmerParams};
use crate::task::{SenseBehind, TaskParams};

/// The value of one setting.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// A real number.
    Number(f64),
    /// A non-negative integer.
    Count(u64),
    /// True or false.
    Flag(bool),
    /// One of a few names.
    Name(String),
}

/// What kind of value a setting takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A real number.
    Number,
    /// A non-negative integer.
    Count,
    /// True or false.
    Flag,
    /// One of these names.
    Name(&'static [&'static str]),
}

/// The physics and task parameters of a batch of tasks.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Settings {
    /// The swimmers' physics.
    pub swimmer: SwimmerParams,
    /// The task.
    pub task: TaskParams,
}

/// One parameter: its name, kind, whether it belongs to the task, and how to read and write it.
pub struct Setting {
    /// The name (the field's).
    pub name: &'static str,
    /// What it takes.
    pub kind: Kind,
    /// A task parameter (absent from a physics-only front end such as `Swimmers`).
    pub task: bool,
    get: fn(&Settings) -> Value,
    set: fn(&mut Settings, Value) -> Result<(), SwimmerError>,
}

impl Setting {
    /// Its value in `s`.
    pub fn get(&self, s: &Settings) -> Value {
        (self.get)(s)
    }

    /// Sets it in `s`; a value of the wrong kind (or an unknown name) is an error naming it.
    pub fn set(&self, s: &mut Settings, value: Value) -> Result<(), SwimmerError> {
        (self.set)(s, value)
    }

    /// What the setting expects, in words.
    pub fn expected(&self) -> &'static str {
        match self.kind {
            Kind::Number => "a number",
            Kind::Count => "a non-negative integer",
            Kind::Flag => "True or False",
            Kind::Name(_) => "a string",
        }
    }
}

fn wrong(name: &'static str, expected: &'static str, got: Value) -> Result<(), SwimmerError> {
    Err(SwimmerError::WrongKind { name, expected, got: format!("{got:?}") })
}

macro_rules! number {
    ($owner:ident . $field:ident, $task:expr) => {
        Setting {
            name: stringify!($field),
            kind: Kind::Number,
            task: $task,
            get: |s| Value::Number(s.$owner.$field),
            set: |s, v| match v {
                Value::Number(x) => {
                    s.$owner.$field = x;
                    Ok(())
                }
                other => wrong(stringify!($field), "a number", other),
            },
        }
    };
}

macro_rules! flag {
    ($name:literal, $($path:ident).+, $task:expr) => {
        Setting {
            name: $name,
            kind: Kind::Flag,
            task: $task,
            get: |s| Value::Flag(s.$($path).+),
            set: |s, v| match v {
                Value::Flag(x) => { s.$($path).+ = x; Ok(()) },
                other => wrong($name, "True or False", other),
            },
        }
    };
}

/// A setting that takes one of `$names`, parsed by `$ty::from_name` and shown by its `name()`.
macro_rules! named {
    ($name:literal, $($path:ident).+, $ty:ident, $names:expr, $task:expr) => {
        Setting {
            name: $name,
            kind: Kind::Name($names),
            task: $task,
            get: |s| Value::Name(s.$($path).+.name().to_string()),
            set: |s, v| match v {
                Value::Name(x) => { s.$($path).+ = $ty::from_name(&x)?; Ok(()) },
                other => wrong($name, "a string", other),
            },
        }
    };
}

/// Every setting, physics first, in the order the front ends list them.
pub static SETTINGS: &[Setting] = &[
    number!(swimmer.radius, false),
    number!(swimmer.arm_extended, false),
    number!(swimmer.arm_contracted, false),
    number!(swimmer.viscosity, false),
    named!("mobility", swimmer.mobility, Mobility, &["oseen", "rpy"], false),
    named!("integrator", swimmer.integrator, Integrator, &["collocation", "rk4"], false),
    Setting {
        name: "substeps",
        kind: Kind::Count,
        task: false,
        get: |s| Value::Count(s.swimmer.substeps as u64),
        set: |s, v| match v {
            Value::Count(x) => {
                s.swimmer.substeps = usize::try_from(x).unwrap_or(usize::MAX);
                Ok(())
            }
            other => wrong("substeps", "a non-negative integer", other),
        },
    },
    flag!("tabulate", swimmer.tabulate, false),
    number!(task.d_lower, true),
    number!(task.d_soft, true),
    number!(task.d_upper, true),
    number!(task.r_soft, true),
    number!(task.r_terminate, true),
    Setting {
        name: "max_steps",
        kind: Kind::Count,
        task: true,
        get: |s| Value::Count(s.task.max_steps),
        set: |s, v| match v {
            Value::Count(x) => {
                s.task.max_steps = x;
                Ok(())
            }
            other => wrong("max_steps", "a non-negative integer", other),
        },
    },
    number!(task.reset_gap_low, true),
    number!(task.reset_gap_high, true),
    number!(task.reset_start_share, true),
    number!(task.reset_start_gap, true),
    flag!("sense_neighbour_arms", task.sensing.neighbour_arms, true),
    flag!("sense_chain_ends", task.sensing.chain_ends, true),
    named!("sense_behind", task.sensing.behind, SenseBehind, &["all", "head", "none"], true),
];

/// The setting called `name`, if there is one.
pub fn find(name: &str) -> Option<&'static Setting> {
    SETTINGS.iter().find(|s| s.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_setting_reads_back_what_was_written_and_names_are_unique() {
        let mut s = Settings::default();
        for (i, setting) in SETTINGS.iter().enumerate() {
            assert!(SETTINGS[..i].iter().all(|o| o.name != setting.name), "{} twice", setting.name);
            let value = match setting.kind {
                Kind::Number => Value::Number(1.25 + i as f64),
                Kind::Count => Value::Count(3 + i as u64),
                Kind::Flag => Value::Flag(!matches!(setting.get(&s), Value::Flag(true))),
                Kind::Name(names) => Value::Name(names[names.len() - 1].to_string()),
            };
            setting.set(&mut s, value.clone()).unwrap();
            assert_eq!(setting.get(&s), value, "{}", setting.name);
            assert!(setting.set(&mut s, Value::Name("nonsense".into())).is_err());
        }
        assert_ne!(s, Settings::default());
        assert!(find("radius").is_some() && find("nonsense").is_none());
    }
}
