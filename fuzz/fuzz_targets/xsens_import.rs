//! The Xsens export parser on arbitrary text.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(f) = kneelog_ingest::xsens::parse(&text, "fuzz.txt") {
        // Alignment of a file with itself exercises the numeric path on parsed data.
        let _ = kneelog_ingest::xsens::estimate_alignment(&f, &f);
    }
});
