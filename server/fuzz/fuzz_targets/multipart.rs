//! `POST /maps` multipart bodies: the first byte picks one of a few boundaries (the
//! content-type a client sends), the rest is the body; what decodes goes on through the upload
//! parser, as the server does.
#![no_main]

use colabsfm_server::api::rest::decode;
use colabsfm_server::ingest;
use libfuzzer_sys::fuzz_target;

static RUNTIME: std::sync::LazyLock<tokio::runtime::Runtime> = std::sync::LazyLock::new(|| {
    tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("runtime")
});

const BOUNDARIES: [&str; 4] = ["X", "boundary", "----colabsfm0123", "a\"b"];

fuzz_target!(|input: &[u8]| {
    let Some((&pick, body)) = input.split_first() else {
        return;
    };
    let boundary = BOUNDARIES[usize::from(pick) % BOUNDARIES.len()];
    let content_type = if pick & 0x80 == 0 {
        format!("multipart/form-data; boundary={boundary}")
    } else {
        format!("multipart/form-data; boundary=\"{boundary}\"")
    };
    let decoded = RUNTIME.block_on(decode::multipart_upload(&content_type, body.to_vec(), 1 << 20));
    if let Ok((_, data)) = decoded {
        let _ = ingest::parse(&data, 100_000);
    }
});
