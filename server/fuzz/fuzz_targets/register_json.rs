//! `POST /register` JSON bodies, then the mode and method names they carry.
#![no_main]

use colabsfm_server::api::rest::decode;
use libfuzzer_sys::fuzz_target;
use model::registration::method::Method;
use model::Mode;

fuzz_target!(|input: &[u8]| {
    if let Ok(r) = decode::register_json(input) {
        if let Some(m) = r.mode {
            let _ = m.parse::<Mode>();
        }
        if let Some(m) = r.method {
            let _ = m.parse::<Method>();
        }
    }
});
