//! Loose COLMAP model files (multipart uploads): the input is split into cameras, images and
//! points3D at the offsets its first four bytes give, named `.bin` or `.txt` by the first bit.
#![no_main]

use colabsfm_server::ingest::{self, UploadData};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: &[u8]| {
    if input.len() < 4 {
        return;
    }
    let (head, rest) = input.split_at(4);
    let ext = if head[0] & 1 == 0 { "bin" } else { "txt" };
    let n = rest.len();
    let a = (usize::from(u16::from_le_bytes([head[1], head[2]])) % (n + 1)).min(n);
    let b = (a + usize::from(head[3]) * 64 % (n - a + 1)).min(n);
    let files = vec![
        (format!("cameras.{ext}"), rest[..a].to_vec()),
        (format!("images.{ext}"), rest[a..b].to_vec()),
        (format!("points3D.{ext}"), rest[b..].to_vec()),
    ];
    let _ = ingest::parse(&UploadData::ColmapFiles(files), 100_000);
});
