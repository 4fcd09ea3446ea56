//! The damage-tolerant side on arbitrary bytes: doctor, recover (and the recovered file must
//! itself be clean and readable), and the strict streamed-record view.
#![no_main]

use std::io::Cursor;

use kneelog_mcap::doctor::{DoctorOptions, Severity, doctor_bytes};
use kneelog_mcap::recover::recover_bytes;
use kneelog_mcap::scan::ScanOptions;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let scan = ScanOptions {
        max_record_bytes: 16 << 20,
        verify_crc: true,
    };
    let opts = DoctorOptions {
        scan: scan.clone(),
        ..Default::default()
    };
    let rep = doctor_bytes(data, &opts).expect("doctor only fails on I/O");
    assert!(rep.scan.max_buffer_bytes <= (1 << 20) + 3 * (16 << 20) + 4 * data.len() as u64);
    let (out, rr) = recover_bytes(data, Cursor::new(Vec::new()), &scan).expect("recover");
    let out = out.into_inner();
    let clean = doctor_bytes(&out, &opts).expect("doctor of the output");
    // The output is valid MCAP whatever the input: no structural error (its messages may
    // still fail to decode with their schema; timing findings are warnings).
    let structural = clean
        .issues
        .iter()
        .filter(|i| i.severity == Severity::Error && i.code != "decode" && i.code != "schema")
        .count();
    assert_eq!(structural, 0, "recovered file has errors: {:?}", clean.issues);
    assert_eq!(
        clean.channels.iter().map(|c| c.message_count).sum::<u64>(),
        rr.messages_saved
    );
    let _ = kneelog_mcap::records::stream_records(data);
});
