//! Numbers from the command line, checked where clap parses them: a value that
//! cannot mean anything here (outside its range, infinite, NaN) is a usage error
//! that names the range, not a panic later where it becomes a `Duration`.

use std::fmt::Display;
use std::str::FromStr;

/// A clap value parser for a number in `min..=max`:
/// `#[arg(long, value_parser = number_in(1.0, 86_400.0))]`.
pub fn number_in<T>(
    min: T,
    max: T,
) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: FromStr + PartialOrd + Display + Copy + Send + Sync + 'static,
    T::Err: Display,
{
    move |text: &str| {
        let value: T = text.trim().parse().map_err(|error| format!("{error}"))?;
        // `contains` is false for NaN, so NaN is refused with the rest.
        if (min..=max).contains(&value) {
            Ok(value)
        } else {
            Err(format!("must be between {min} and {max}"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_outside_the_range_or_not_finite_are_refused() {
        let seconds = number_in(1.0f64, 86_400.0);
        assert_eq!(seconds("15"), Ok(15.0));
        assert_eq!(seconds(" 1 "), Ok(1.0));
        assert_eq!(seconds("86400"), Ok(86_400.0));
        for bad in ["0.5", "86401", "inf", "-inf", "NaN", "1e30"] {
            assert_eq!(
                seconds(bad),
                Err("must be between 1 and 86400".to_owned()),
                "{bad}"
            );
        }
        assert!(seconds("ten").unwrap_err().contains("invalid float"));
        let count = number_in(1u32, 10);
        assert_eq!(count("10"), Ok(10));
        assert!(count("-1").is_err());
    }
}
