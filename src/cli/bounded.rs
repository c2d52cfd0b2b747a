//! The one parser for numeric options: every number a subcommand takes is
//! bounded to a range that makes sense, and an error says the range. Use it
//! as `#[arg(long, value_parser = range(1, 100))]`; clap names the option.

use std::fmt::Display;
use std::str::FromStr;

/// A number from `min` to `max`, both included. NaN is never in range.
pub fn range<T>(min: T, max: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
where
    T: FromStr + PartialOrd + Display + Copy + Send + Sync + 'static,
{
    move |s| check(s, min, max, false)
}

/// A number greater than `min` and at most `max` (a rate, a scale: > 0).
pub fn above<T>(min: T, max: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
where
    T: FromStr + PartialOrd + Display + Copy + Send + Sync + 'static,
{
    move |s| check(s, min, max, true)
}

fn check<T>(s: &str, min: T, max: T, open: bool) -> Result<T, String>
where
    T: FromStr + PartialOrd + Display + Copy,
{
    let expected = if open {
        format!("greater than {min} and at most {max}")
    } else {
        format!("from {min} to {max}")
    };
    let v: T = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number; expected one {expected}"))?;
    // Written so that NaN, which compares false, is out of range.
    let above_min = if open { v > min } else { v >= min };
    if !(above_min && v <= max) {
        return Err(format!("{s} is out of range: expected a number {expected}"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_nan_infinity_and_huge() {
        let fps = range(0.1f64, 1000.0);
        assert_eq!(fps("30").unwrap(), 30.0);
        for bad in ["0", "1e9", "1e308", "NaN", "inf", "-1", "1e-300"] {
            let e = fps(bad).unwrap_err();
            assert!(e.contains("from 0.1 to 1000"), "{bad}: {e}");
        }
        let lr = above(0.0f64, 1.0);
        assert!(lr("0")
            .unwrap_err()
            .contains("greater than 0 and at most 1"));
        assert_eq!(lr("1e-5").unwrap(), 1e-5);
        let n = range(1usize, 100);
        assert_eq!(n("1").unwrap(), 1);
        assert!(n("101").unwrap_err().contains("from 1 to 100"));
        assert!(n("x").unwrap_err().contains("not a number"));
    }
}
