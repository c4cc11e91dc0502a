//! Shared helpers of the text formats: exact float printing and located field parsing.

use std::fmt::Write as _;
use std::str::FromStr;

use super::FormatError;

/// Appends `x` so that parsing the text gives back exactly `x` (shortest round-trip digits).
/// Plain decimal notation in [1e-5, 1e16) and for 0; exponent notation (`1.5e-7`, `3e20`)
/// outside, so huge or tiny values stay short. Non-finite values print as `NaN`, `inf`, `-inf`,
/// which Rust's and C's parsers read back.
pub(crate) fn push_f64(out: &mut String, x: f64) {
    let a = x.abs();
    // `write!` to a String cannot fail.
    if x == 0.0 || !x.is_finite() || (1e-5..1e16).contains(&a) {
        let _ = write!(out, "{x}");
    } else {
        let _ = write!(out, "{x:e}");
    }
}

/// Appends any `Display` value.
pub(crate) fn push<T: std::fmt::Display>(out: &mut String, x: T) {
    let _ = write!(out, "{x}");
}

/// The lines of a text file with their 1-based numbers, without line terminators (`\n` or
/// `\r\n`) and without a leading byte-order mark.
pub(crate) fn numbered_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    text.split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
}

/// Whether a line carries no data (blank, or a `#` comment).
pub(crate) fn is_blank_or_comment(line: &str) -> bool {
    let t = line.trim_start();
    t.is_empty() || t.starts_with('#')
}

/// Parses text that arrived as bytes, locating invalid UTF-8 by line.
pub(crate) fn utf8<'a>(file: &str, data: &'a [u8]) -> Result<&'a str, FormatError> {
    std::str::from_utf8(data).map_err(|e| {
        let valid = &data[..e.valid_up_to()];
        FormatError::Text {
            file: file.to_string(),
            line: 1 + valid.iter().filter(|&&b| b == b'\n').count(),
            problem: format!("invalid UTF-8 at byte {}", e.valid_up_to()),
        }
    })
}

/// Located parsing of whitespace-separated fields on one line.
pub(crate) struct LineFields<'a> {
    pub(crate) file: &'a str,
    pub(crate) line: usize,
}

impl LineFields<'_> {
    pub(crate) fn error(&self, problem: impl Into<String>) -> FormatError {
        FormatError::Text {
            file: self.file.to_string(),
            line: self.line,
            problem: problem.into(),
        }
    }

    /// Parses one field, naming it in the error.
    pub(crate) fn parse<T: FromStr>(
        &self,
        token: Option<&str>,
        what: &str,
    ) -> Result<T, FormatError> {
        let Some(tok) = token else {
            return Err(self.error(format!("missing {what}")));
        };
        tok.parse::<T>()
            .map_err(|_| self.error(format!("{what} '{}' is not valid", clip(tok))))
    }

    /// Parses a float that must be finite.
    pub(crate) fn finite(&self, token: Option<&str>, what: &str) -> Result<f64, FormatError> {
        let v: f64 = self.parse(token, what)?;
        if !v.is_finite() {
            return Err(self.error(format!("{what} is not finite ({v})")));
        }
        Ok(v)
    }
}

/// A token shortened for an error message (hostile input can hold megabyte-long tokens).
pub(crate) fn clip(s: &str) -> String {
    const MAX: usize = 40;
    if s.chars().count() <= MAX {
        s.to_string()
    } else {
        let head: String = s.chars().take(MAX).collect();
        format!("{head}…")
    }
}

/// Splits off the first `n` whitespace-separated fields of a trimmed line; returns them with
/// the rest of the line after the whitespace that follows the last field (may be empty).
/// `None` when the line has fewer than `n` fields.
pub(crate) fn split_fields(line: &str, n: usize) -> Option<(Vec<&str>, &str)> {
    let bytes = line.as_bytes();
    let mut fields = Vec::with_capacity(n);
    let mut i = 0;
    while fields.len() < n {
        while i < bytes.len() && bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if i == bytes.len() {
            return None;
        }
        let start = i;
        while i < bytes.len() && !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        // ASCII whitespace never occurs inside a multi-byte UTF-8 sequence, so these byte
        // positions are char boundaries.
        fields.push(&line[start..i]);
    }
    while i < bytes.len() && bytes[i].is_ascii_whitespace() {
        i += 1;
    }
    Some((fields, &line[i..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_round_trip_exactly() {
        for x in [
            0.0,
            -0.0,
            1.0,
            0.1,
            -2559.81,
            1e-5,
            9.99e-6,
            1.5e-300,
            f64::MIN_POSITIVE,
            5e-324,
            1e16,
            f64::MAX,
            std::f64::consts::PI,
            1.0 / 3.0,
        ] {
            let mut s = String::new();
            push_f64(&mut s, x);
            let back: f64 = s.parse().expect("parses");
            assert_eq!(back.to_bits(), x.to_bits(), "{x} printed as {s}");
            assert!(s.len() <= 24, "{x} printed as {s}");
        }
        let mut s = String::new();
        push_f64(&mut s, f64::NAN);
        assert!(s.parse::<f64>().expect("nan").is_nan());
    }

    #[test]
    fn splits_fields_and_keeps_the_rest() {
        let (f, rest) = split_fields("1  2\t3 my image 01.jpg", 3).expect("fields");
        assert_eq!(f, ["1", "2", "3"]);
        assert_eq!(rest, "my image 01.jpg");
        assert_eq!(split_fields("1 2", 3), None);
        assert_eq!(split_fields("1 2 3", 3).map(|(_, r)| r), Some(""));
    }

    #[test]
    fn lines_are_numbered_without_terminators() {
        let lines: Vec<_> = numbered_lines("\u{feff}a\r\nb\n\nc").collect();
        assert_eq!(lines, [(1, "a"), (2, "b"), (3, ""), (4, "c")]);
    }
}
