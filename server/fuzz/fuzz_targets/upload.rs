//! One upload body through `ingest::parse`: the first byte picks the declared format (detected,
//! PLY, COLMAP tar, packed), the rest is the body. Any input must give a cloud or an error,
//! never a panic, and a cloud must respect the point limit and be finite.
#![no_main]

use colabsfm_server::ingest::{self, UploadData, UploadFormat};
use libfuzzer_sys::fuzz_target;

const MAX_POINTS: u64 = 100_000;

fuzz_target!(|input: &[u8]| {
    let Some((&selector, body)) = input.split_first() else {
        return;
    };
    let format = match selector % 4 {
        0 => None,
        1 => Some(UploadFormat::Ply),
        2 => Some(UploadFormat::ColmapTar),
        _ => Some(UploadFormat::Packed),
    };
    let data = UploadData::Bytes {
        format,
        data: body.to_vec(),
    };
    if let Ok((cloud, _)) = ingest::parse(&data, MAX_POINTS) {
        assert!(cloud.len() as u64 <= MAX_POINTS);
        assert!(cloud
            .points()
            .iter()
            .all(|p| p.coords.iter().all(|c| c.is_finite())));
    }
});
