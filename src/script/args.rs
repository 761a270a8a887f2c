//! Argument checking for native script functions: numbers given as int or float, options maps
//! with named keys, and range checks whose messages name the function, the argument and the
//! allowed range — so a script author sees exactly what was expected. Native work that stops for
//! an interrupt returns [`interrupted`] (or a library error caused by
//! [`Interrupted`](crate::interrupt::Interrupted), through [`lib_err`]), never a message string.

use crate::interrupt::{is_interrupt, Interrupted};
use rhai::{Dynamic, EvalAltResult, Map};

pub type RhaiResult<T> = Result<T, Box<EvalAltResult>>;

/// A runtime error with `message`; the engine attaches the call position.
pub fn fail<T>(message: impl Into<String>) -> RhaiResult<T> {
    Err(Box::new(EvalAltResult::ErrorRuntime(
        Dynamic::from(message.into()),
        rhai::Position::NONE,
    )))
}

/// Converts a library error into a script error prefixed by the function name, with each cause
/// of its source chain once. An error caused by [`Interrupted`] becomes the interrupt itself.
pub fn lib_err<E: std::error::Error + 'static>(
    func: &str,
) -> impl Fn(E) -> Box<EvalAltResult> + '_ {
    move |e| {
        if is_interrupt(&e) {
            return Interrupted.into();
        }
        Box::new(EvalAltResult::ErrorRuntime(
            Dynamic::from(format!("{func}(): {}", super::error::chain(&e))),
            rhai::Position::NONE,
        ))
    }
}

/// Native work stopped at a safe point because the run was interrupted (Ctrl-C, SIGTERM).
/// The engine ends the run as `interrupted`; a script's `try`/`catch` cannot swallow it.
pub fn interrupted<T>() -> RhaiResult<T> {
    Err(Interrupted.into())
}

/// The interrupt as Rhai's uncatchable "terminated" error carrying the [`Interrupted`] token,
/// the same one the engine's per-operation check raises.
impl From<Interrupted> for Box<EvalAltResult> {
    fn from(token: Interrupted) -> Self {
        Box::new(EvalAltResult::ErrorTerminated(
            Dynamic::from(token),
            rhai::Position::NONE,
        ))
    }
}

fn type_of(v: &Dynamic) -> String {
    if v.is_unit() {
        "()".into()
    } else {
        v.type_name().replace("&str | ImmutableString", "string")
    }
}

/// A number (int or float) for argument `arg` of `func`.
pub fn num(v: &Dynamic, func: &str, arg: &str) -> RhaiResult<f64> {
    if let Ok(x) = v.as_float() {
        Ok(x)
    } else if let Ok(i) = v.as_int() {
        Ok(i as f64)
    } else {
        fail(format!(
            "{func}(): argument `{arg}` must be a number, got {} `{v}`",
            type_of(v)
        ))
    }
}

/// A finite number within `[lo, hi]` (`unit` completes the message, e.g. "V").
pub fn num_in(v: &Dynamic, func: &str, arg: &str, lo: f64, hi: f64, unit: &str) -> RhaiResult<f64> {
    let x = num(v, func, arg)?;
    check_range(x, func, arg, lo, hi, unit)
}

pub fn check_range(x: f64, func: &str, arg: &str, lo: f64, hi: f64, unit: &str) -> RhaiResult<f64> {
    if x.is_finite() && x >= lo && x <= hi {
        Ok(x)
    } else {
        let u = if unit.is_empty() {
            String::new()
        } else {
            format!(" {unit}")
        };
        fail(format!(
            "{func}(): argument `{arg}` = {x} is out of range: allowed {lo} to {hi}{u}"
        ))
    }
}

/// A non-negative integer count.
pub fn count(v: &Dynamic, func: &str, arg: &str, max: i64) -> RhaiResult<usize> {
    match v.as_int() {
        Ok(i) if (0..=max).contains(&i) => Ok(i as usize),
        Ok(i) => fail(format!(
            "{func}(): argument `{arg}` = {i} is out of range: allowed 0 to {max}"
        )),
        Err(_) => fail(format!(
            "{func}(): argument `{arg}` must be an integer, got {} `{v}`",
            type_of(v)
        )),
    }
}

/// A string argument.
pub fn text(v: &Dynamic, func: &str, arg: &str) -> RhaiResult<String> {
    v.clone().into_string().or_else(|_| {
        fail(format!(
            "{func}(): argument `{arg}` must be a string, got {} `{v}`",
            type_of(v)
        ))
    })
}

/// Reads keys of an options map, rejecting unknown keys (typos) with the list of known ones.
pub struct Options<'a> {
    map: &'a Map,
    func: &'a str,
    known: &'a [&'a str],
}

impl<'a> Options<'a> {
    pub fn new(map: &'a Map, func: &'a str, known: &'a [&'a str]) -> RhaiResult<Options<'a>> {
        if let Some(k) = map.keys().find(|k| !known.contains(&k.as_str())) {
            return fail(format!(
                "{func}(): unknown option `{k}` (known options: {})",
                known.join(", ")
            ));
        }
        Ok(Options { map, func, known })
    }

    fn get(&self, key: &str) -> Option<&Dynamic> {
        debug_assert!(self.known.contains(&key), "undeclared option {key}");
        self.map.get(key)
    }

    pub fn num_or(&self, key: &str, default: f64, lo: f64, hi: f64, unit: &str) -> RhaiResult<f64> {
        match self.get(key) {
            Some(v) => num_in(v, self.func, key, lo, hi, unit),
            None => Ok(default),
        }
    }

    pub fn num_opt(&self, key: &str, lo: f64, hi: f64, unit: &str) -> RhaiResult<Option<f64>> {
        self.get(key)
            .map(|v| num_in(v, self.func, key, lo, hi, unit))
            .transpose()
    }

    pub fn count_or(&self, key: &str, default: usize, max: i64) -> RhaiResult<usize> {
        match self.get(key) {
            Some(v) => count(v, self.func, key, max),
            None => Ok(default),
        }
    }

    pub fn text_or(&self, key: &str, default: &str) -> RhaiResult<String> {
        match self.get(key) {
            Some(v) => text(v, self.func, key),
            None => Ok(default.to_string()),
        }
    }

    pub fn text_opt(&self, key: &str) -> RhaiResult<Option<String>> {
        self.get(key).map(|v| text(v, self.func, key)).transpose()
    }

    pub fn bool_or(&self, key: &str, default: bool) -> RhaiResult<bool> {
        match self.get(key) {
            Some(v) => v.as_bool().or_else(|_| {
                fail(format!(
                    "{}(): option `{key}` must be true or false, got {} `{v}`",
                    self.func,
                    type_of(v)
                ))
            }),
            None => Ok(default),
        }
    }

    /// An array of numbers.
    pub fn nums_opt(
        &self,
        key: &str,
        lo: f64,
        hi: f64,
        unit: &str,
    ) -> RhaiResult<Option<Vec<f64>>> {
        let Some(v) = self.get(key) else {
            return Ok(None);
        };
        let arr = v.clone().into_array().or_else(|_| {
            fail(format!(
                "{}(): option `{key}` must be an array of numbers, got {}",
                self.func,
                type_of(v)
            ))
        })?;
        arr.iter()
            .enumerate()
            .map(|(i, x)| num_in(x, self.func, &format!("{key}[{i}]"), lo, hi, unit))
            .collect::<RhaiResult<Vec<f64>>>()
            .map(Some)
    }

    pub fn raw(&self, key: &str) -> Option<&Dynamic> {
        self.get(key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg<T: std::fmt::Debug>(r: RhaiResult<T>) -> String {
        match *r.unwrap_err() {
            EvalAltResult::ErrorRuntime(v, _) => v.to_string(),
            other => other.to_string(),
        }
    }

    #[test]
    fn messages_name_function_argument_and_range() {
        assert_eq!(num(&Dynamic::from(3_i64), "f", "a").unwrap(), 3.0);
        assert_eq!(
            msg(num_in(
                &Dynamic::from(160.0),
                "drive",
                "amplitude_v",
                0.0,
                150.0,
                "V"
            )),
            "drive(): argument `amplitude_v` = 160 is out of range: allowed 0 to 150 V"
        );
        assert_eq!(
            msg(num(&Dynamic::from("x"), "drive", "frequency_hz")),
            "drive(): argument `frequency_hz` must be a number, got string `x`"
        );
        let mut m = Map::new();
        m.insert("amplitud_v".into(), Dynamic::from(1.0));
        let e = msg(Options::new(&m, "drive", &["amplitude_v"]).map(|_| ()));
        assert_eq!(
            e,
            "drive(): unknown option `amplitud_v` (known options: amplitude_v)"
        );
    }
}
