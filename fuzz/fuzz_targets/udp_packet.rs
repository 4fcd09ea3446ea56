//! The UDP datagram parser: never panics; whatever decodes re-encodes to bytes that decode
//! to the same packet (compared as bytes, so NaN payloads compare equal).
#![no_main]

use kneelog_ingest::protocol::Packet;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(p) = Packet::decode(data) {
        let mut out = Vec::new();
        p.encode(&mut out);
        let again = Packet::decode(&out).expect("a re-encoded packet decodes");
        let mut out2 = Vec::new();
        again.encode(&mut out2);
        assert_eq!(out, out2);
    }
});
