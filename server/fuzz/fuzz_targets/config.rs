//! The configuration as operators give it: each input line is a `--set KEY=VALUE` flag, or an
//! environment variable when it starts with `COLABSFM_`. Loading must answer a configuration
//! or an error naming the problem, never panic; a loaded configuration must be usable (its
//! durations convert, as the server converts them).
#![no_main]

use colabsfm_server::config::{Config, ConfigFlags};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: &[u8]| {
    let Ok(text) = std::str::from_utf8(input) else {
        return;
    };
    let mut flags = ConfigFlags::default();
    let mut vars = Vec::new();
    for line in text.lines().take(16) {
        match line
            .strip_prefix("COLABSFM_")
            .and_then(|l| l.split_once('='))
        {
            Some((k, v)) => vars.push((format!("COLABSFM_{k}"), v.to_string())),
            None => flags.set.push(line.to_string()),
        }
    }
    if let Ok(c) = Config::load(&flags, vars, &[]) {
        let _ = c.limits.connections();
        let _ = std::time::Duration::from_secs_f64(c.jobs.lease_s);
        let _ = std::time::Duration::from_secs_f64(c.jobs.sync_timeout_s);
        let _ = std::time::Duration::from_secs_f64(c.limits.request_timeout_s);
    }
});
