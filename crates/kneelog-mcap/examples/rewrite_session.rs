//! Re-writes an MCAP file through [`SessionWriter`] in its own file order (metadata,
//! messages with their publish times, attachments), as the recorder that made it would
//! with the current writer: `cargo run --release -p kneelog-mcap --example rewrite_session
//! -- IN OUT`. Lets a golden file follow a writer change without rebuilding the `kneelog`
//! binary; valid only for files whose recorder made no explicit flushes (chunks closed by
//! the writer's own rules), such as `kneelog record sim` output.

use std::collections::BTreeMap;
use std::path::Path;

use kneelog_mcap::records::{Field, stream_records};
use kneelog_mcap::{SessionReader, SessionWriter, WriterOptions};

fn uint(r: &kneelog_mcap::records::Record, k: &str) -> Result<u64, String> {
    match r.fields.iter().find(|(n, _)| *n == k) {
        Some((_, Field::Uint(v))) => Ok(*v),
        _ => Err(format!("{} without {k}", r.kind)),
    }
}

fn get<'a>(r: &'a kneelog_mcap::records::Record, k: &str) -> Result<&'a Field, String> {
    r.fields
        .iter()
        .find(|(n, _)| *n == k)
        .map(|(_, f)| f)
        .ok_or_else(|| format!("{} without {k}", r.kind))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (input, output) = (
        Path::new(args.get(1).ok_or("IN")?),
        Path::new(args.get(2).ok_or("OUT")?),
    );
    let r = SessionReader::open(input)?;
    let specs: BTreeMap<u16, _> = r
        .channel_ids()
        .into_iter()
        .map(|(id, _, s)| (id, s))
        .collect();
    let records = stream_records(std::fs::File::open(input)?)?;
    let mut w = SessionWriter::create(output, WriterOptions::default())?;
    for rec in &records {
        match rec.kind {
            "Metadata" => {
                let (Field::Str(name), Field::StrMap(md)) =
                    (get(rec, "name")?, get(rec, "metadata")?)
                else {
                    return Err("bad metadata".into());
                };
                w.write_metadata(name, md)?;
            }
            "Message" => {
                let id = u16::try_from(uint(rec, "channel_id")?)?;
                let spec = specs.get(&id).ok_or("unknown channel")?;
                let Field::Bytes(data) = get(rec, "data")? else {
                    return Err("bad message".into());
                };
                w.write_raw(
                    spec,
                    uint(rec, "log_time")?,
                    uint(rec, "publish_time")?,
                    data,
                )?;
            }
            "Attachment" => {
                let (Field::Str(name), Field::Str(mt), Field::Bytes(data)) = (
                    get(rec, "name")?,
                    get(rec, "media_type")?,
                    get(rec, "data")?,
                ) else {
                    return Err("bad attachment".into());
                };
                w.write_attachment(name, mt, uint(rec, "log_time")?, data)?;
            }
            _ => {}
        }
    }
    let st = w.finish()?;
    println!("rewrote {} messages, {} chunks", st.messages, st.chunks);
    Ok(())
}
