//! A bounds-checked little-endian reader over untrusted bytes.

use super::FormatError;

/// Reads fields front to back; every read checks the remaining length and reports the offset
/// of the field that could not be read.
pub(crate) struct Cursor<'a> {
    file: &'a str,
    data: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(file: &'a str, data: &'a [u8]) -> Self {
        Self { file, data, pos: 0 }
    }

    /// Byte offset of the next read.
    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    /// An error about the field starting at byte `at`.
    pub(crate) fn error_at(&self, at: usize, problem: impl Into<String>) -> FormatError {
        FormatError::Binary {
            file: self.file.to_string(),
            offset: at as u64,
            problem: problem.into(),
        }
    }

    pub(crate) fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], FormatError> {
        if n > self.remaining() {
            return Err(self.error_at(
                self.pos,
                format!(
                    "truncated: {what} needs {n} bytes but only {} remain",
                    self.remaining()
                ),
            ));
        }
        let out = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], FormatError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, what: &str) -> Result<u8, FormatError> {
        Ok(self.array::<1>(what)?[0])
    }

    pub(crate) fn i8(&mut self, what: &str) -> Result<i8, FormatError> {
        Ok(i8::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u16(&mut self, what: &str) -> Result<u16, FormatError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn i16(&mut self, what: &str) -> Result<i16, FormatError> {
        Ok(i16::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u32(&mut self, what: &str) -> Result<u32, FormatError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn i32(&mut self, what: &str) -> Result<i32, FormatError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u64(&mut self, what: &str) -> Result<u64, FormatError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn f32(&mut self, what: &str) -> Result<f32, FormatError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn f64(&mut self, what: &str) -> Result<f64, FormatError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// An `f64` that must be finite.
    pub(crate) fn finite_f64(&mut self, what: &str) -> Result<f64, FormatError> {
        let at = self.pos;
        let v = self.f64(what)?;
        if !v.is_finite() {
            return Err(self.error_at(at, format!("{what} is not finite ({v})")));
        }
        Ok(v)
    }

    /// A `u64` item count, checked against the bytes left: `count` items of at least
    /// `min_item_bytes` each must fit, so a hostile count can never drive an allocation.
    pub(crate) fn count(
        &mut self,
        what: &str,
        min_item_bytes: usize,
    ) -> Result<usize, FormatError> {
        let at = self.pos;
        let n = self.u64(what)?;
        let fits = self.remaining() / min_item_bytes.max(1);
        match usize::try_from(n) {
            Ok(n) if n <= fits => Ok(n),
            _ => Err(self.error_at(
                at,
                format!(
                    "{what} is {n}, but {} bytes remain, room for at most {fits} of at least \
                     {min_item_bytes} bytes each",
                    self.remaining()
                ),
            )),
        }
    }

    /// A NUL-terminated string (the NUL is consumed, not returned). Invalid UTF-8 is replaced
    /// with U+FFFD.
    pub(crate) fn c_string(&mut self, what: &str) -> Result<String, FormatError> {
        let rest = &self.data[self.pos..];
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(self.error_at(
                self.pos,
                format!("truncated: {what} has no terminating NUL"),
            ));
        };
        let s = String::from_utf8_lossy(&rest[..len]).into_owned();
        self.pos += len + 1;
        Ok(s)
    }

    /// Fails unless every byte was consumed.
    pub(crate) fn finish(&self, what: &str) -> Result<(), FormatError> {
        if self.remaining() > 0 {
            return Err(self.error_at(
                self.pos,
                format!(
                    "{} unexpected bytes after the last {what}",
                    self.remaining()
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_little_endian_and_reports_offsets() {
        let mut data = Vec::new();
        data.extend_from_slice(&7u32.to_le_bytes());
        data.extend_from_slice(&1.5f64.to_le_bytes());
        data.extend_from_slice(b"ab\0");
        data.push(9);
        let mut c = Cursor::new("f.bin", &data);
        assert_eq!(c.u32("a").ok(), Some(7));
        assert_eq!(c.finite_f64("b").ok(), Some(1.5));
        assert_eq!(c.c_string("name").ok().as_deref(), Some("ab"));
        assert!(c.finish("record").is_err());
        let err = c.u32("c").expect_err("truncated");
        assert!(
            matches!(err, FormatError::Binary { offset: 15, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("f.bin"));
    }

    #[test]
    fn hostile_count_is_refused() {
        let data = (1u64 << 60).to_le_bytes();
        let mut c = Cursor::new("f.bin", &data);
        let err = c.count("number of things", 8).expect_err("too many");
        assert!(
            matches!(err, FormatError::Binary { offset: 0, .. }),
            "{err}"
        );
    }
}
