//! The CSV v1 importer on arbitrary text: an error naming the line, never a panic.
#![no_main]

use std::io::Cursor;

use kneelog_ingest::csv::{CsvOptions, import};
use kneelog_mcap::{SessionWriter, WriterOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut w) = SessionWriter::new(Cursor::new(Vec::new()), WriterOptions::default()) else {
        return;
    };
    let _ = import(Cursor::new(data), "fuzz.csv", &mut w, CsvOptions::default());
    let _ = w.finish();
});
