//! The session reader on arbitrary bytes: open (through a file, the reader's only input),
//! iterate every message, decode the typed samples, read metadata, attachments and info.
//! Errors are fine; panics, hangs and unbounded allocation are not.
#![no_main]

use std::io::Write;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = std::env::temp_dir().join(format!("kneelog-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join("in.mcap");
    let Ok(mut f) = std::fs::File::create(&path) else { return };
    if f.write_all(data).is_err() {
        return;
    }
    drop(f);
    for strict in [false, true] {
        let opts = kneelog_mcap::OpenOptions {
            strict,
            max_record_bytes: 64 << 20,
            ..Default::default()
        };
        let Ok(r) = kneelog_mcap::SessionReader::open_with(&path, opts) else { continue };
        if let Ok(it) = r.messages(&kneelog_mcap::Filter::default()) {
            for m in it {
                let Ok(m) = m else { break };
                let _ = kneelog_mcap::decode_sample(&m);
            }
        }
        let _ = r.metadata();
        for a in r.attachments() {
            let _ = r.attachment_data(a);
        }
        let _ = r.info();
        let _ = kneelog_mcap::events(&r);
    }
});
