//! Keyset pagination of the list calls (Google API conventions, AIP-158): the page size a
//! request asks for, the opaque page tokens (each names the last entry of the page it
//! follows), and cutting a page from a query that read one entry more than the page.

use crate::error::ApiError;

/// The entries per page a list request asks for: `requested` (0: `max`), at most `max`.
pub fn page_size(requested: i32, max: usize) -> Result<usize, ApiError> {
    match requested {
        n if n < 0 => Err(ApiError::InvalidArgument(format!(
            "page_size must not be negative, got {n}"
        ))),
        0 => Ok(max),
        n => Ok((n as usize).min(max)),
    }
}

/// Keeps the first `size` of `rows` (read as `size + 1`, so that one more tells whether a
/// next page exists) and returns the next page's token: `token` of the last row kept, or
/// empty on the last page.
pub fn cut_page<T>(rows: &mut Vec<T>, size: usize, token: impl Fn(&T) -> String) -> String {
    let more = rows.len() > size;
    rows.truncate(size);
    match (more, rows.last()) {
        (true, Some(last)) => token(last),
        _ => String::new(),
    }
}

/// The token after the map with sequence number `seq`.
pub fn map_token(seq: i64) -> String {
    format!("m1.{seq:x}")
}

pub fn parse_map_token(token: &str) -> Result<i64, ApiError> {
    token
        .strip_prefix("m1.")
        .and_then(|h| i64::from_str_radix(h, 16).ok())
        .filter(|s| *s >= 0)
        // Only the exact form this server writes (lowercase hex, no sign or leading zeros).
        .filter(|s| map_token(*s) == token)
        .ok_or_else(|| not_issued(token))
}

/// The token after the job created at `created_at` (ms) with id `id`.
pub fn job_token(created_at: i64, id: &str) -> String {
    format!("j1.{:x}.{id}", created_at.max(0))
}

/// `(created_at, id)` of the job a token was issued after.
pub fn parse_job_token(token: &str) -> Result<(i64, String), ApiError> {
    token
        .strip_prefix("j1.")
        .and_then(|rest| rest.split_once('.'))
        .and_then(|(t, id)| {
            let t = i64::from_str_radix(t, 16).ok().filter(|t| *t >= 0)?;
            let id_ok = !id.is_empty()
                && id.len() <= 64
                && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
            id_ok.then(|| (t, id.to_string()))
        })
        .filter(|(t, id)| job_token(*t, id) == token)
        .ok_or_else(|| not_issued(token))
}

fn not_issued(token: &str) -> ApiError {
    ApiError::InvalidArgument(format!(
        "page_token {:?} is not a token this server issued (pass next_page_token back as it is)",
        token.chars().take(64).collect::<String>()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_read_back_and_strangers_are_refused() {
        assert_eq!(parse_map_token(&map_token(42)).ok(), Some(42));
        assert_eq!(
            parse_job_token(&job_token(1_700, "job_00ff")).ok(),
            Some((1_700, "job_00ff".to_string()))
        );
        // Also tokens that parse but were never issued: uppercase or padded hex, a sign.
        for bad in ["m1.2A", "m1.02a", "m1.+2a", "j1.6A4.job_1", "j1.06a4.job_1"] {
            assert!(parse_map_token(bad).is_err(), "{bad}");
            assert!(parse_job_token(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_map_token("m1.2a").ok(), Some(42));
        for bad in ["", "m1.", "m1.-1", "j1.10", "j1.10.", "j1.10.a;b", "x1.5"] {
            assert!(parse_map_token(bad).is_err(), "{bad}");
            assert!(parse_job_token(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_page_is_cut_with_its_next_token() {
        let mut rows = vec![1, 2, 3];
        assert_eq!(cut_page(&mut rows, 2, |r| r.to_string()), "2");
        assert_eq!(rows, [1, 2]);
        let mut last = vec![1, 2];
        assert_eq!(cut_page(&mut last, 2, |r| r.to_string()), "");
    }
}
