//! The export as one Parquet file (`pd.read_parquet` gives one DataFrame): a flat schema with
//! the export's columns, `t_s` a double and `t_ns` an int64 that every row has, the other
//! columns optional (null where CSV leaves the cell empty), labels as UTF-8 strings; the
//! session's `# key: value` lines as the file's key-value metadata. Rows are buffered and
//! written in row groups of [`ROW_GROUP`] rows, zstd-compressed, so memory stays bounded.

use std::io::Write;
use std::sync::Arc;

use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical, ZstdLevel};
use parquet::data_type::{BoolType, ByteArray, ByteArrayType, DoubleType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::Type;

use super::columns::{Cell, Column, Kind};
use crate::{Context, Result};

/// Rows per row group (about 100 columns of 8 bytes: under 60 MB buffered).
const ROW_GROUP: usize = 1 << 16;

/// The buffered values of one column in the current row group: the values present and, for
/// an optional column, one definition level per row (1 present, 0 null).
enum Buffer {
    Int(Vec<i64>),
    Seconds(Vec<f64>),
    Float(Vec<f64>, Vec<i16>),
    Bool(Vec<bool>, Vec<i16>),
    Text(Vec<ByteArray>, Vec<i16>),
}

impl Buffer {
    fn new(kind: Kind) -> Self {
        match kind {
            Kind::Int => Self::Int(Vec::new()),
            Kind::Seconds => Self::Seconds(Vec::new()),
            Kind::Float => Self::Float(Vec::new(), Vec::new()),
            Kind::Bool => Self::Bool(Vec::new(), Vec::new()),
            Kind::Text => Self::Text(Vec::new(), Vec::new()),
        }
    }

    /// Appends one cell (the caller keeps cells and columns in step).
    fn push(&mut self, c: &Cell) {
        fn opt<T>(vals: &mut Vec<T>, defs: &mut Vec<i16>, v: Option<T>) {
            defs.push(i16::from(v.is_some()));
            vals.extend(v);
        }
        match (self, c) {
            (Self::Int(v), Cell::Int(x)) => v.push(*x),
            (Self::Seconds(v), Cell::Seconds(ns)) => v.push(*ns as f64 * 1e-9),
            (Self::Float(v, d), Cell::Float(x)) => opt(v, d, *x),
            (Self::Bool(v, d), Cell::Bool(x)) => opt(v, d, *x),
            (Self::Text(v, d), Cell::Text(x)) => {
                opt(v, d, x.map(|s| ByteArray::from(s.as_bytes().to_vec())))
            }
            // A cell of another kind is a bug of `columns::cells`; `columns` tests catch it.
            _ => {}
        }
    }

    fn clear(&mut self) {
        match self {
            Self::Int(v) => v.clear(),
            Self::Seconds(v) => v.clear(),
            Self::Float(v, d) => (v.clear(), d.clear()).1,
            Self::Bool(v, d) => (v.clear(), d.clear()).1,
            Self::Text(v, d) => (v.clear(), d.clear()).1,
        }
    }
}

/// The Parquet schema of `cols`.
fn schema(cols: &[Column]) -> Result<Type> {
    let mut fields = Vec::with_capacity(cols.len());
    for c in cols {
        let (physical, repetition, logical) = match c.kind {
            Kind::Int => (Physical::INT64, Repetition::REQUIRED, None),
            Kind::Seconds => (Physical::DOUBLE, Repetition::REQUIRED, None),
            Kind::Float => (Physical::DOUBLE, Repetition::OPTIONAL, None),
            Kind::Bool => (Physical::BOOLEAN, Repetition::OPTIONAL, None),
            Kind::Text => (
                Physical::BYTE_ARRAY,
                Repetition::OPTIONAL,
                Some(LogicalType::String),
            ),
        };
        let t = Type::primitive_type_builder(c.name, physical)
            .with_repetition(repetition)
            .with_logical_type(logical)
            .build()
            .with_context(|| format!("Parquet column {}", c.name))?;
        fields.push(Arc::new(t));
    }
    Type::group_type_builder("kneelog_export")
        .with_fields(fields)
        .build()
        .context("Parquet schema")
}

/// Writes rows into a Parquet file on `out`.
pub(super) struct ParquetSink<W: Write + Send> {
    writer: SerializedFileWriter<W>,
    buffers: Vec<Buffer>,
    rows: usize,
}

impl<W: Write + Send> ParquetSink<W> {
    /// A file with columns `cols` and the key-value metadata `meta`.
    pub fn new(out: W, cols: &[Column], meta: &[(String, String)]) -> Result<Self> {
        let kv = meta
            .iter()
            .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
            .collect();
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::default()))
            .set_key_value_metadata(Some(kv))
            .build();
        let writer = SerializedFileWriter::new(out, Arc::new(schema(cols)?), Arc::new(props))
            .context("starting the Parquet file")?;
        Ok(Self {
            writer,
            buffers: cols.iter().map(|c| Buffer::new(c.kind)).collect(),
            rows: 0,
        })
    }

    /// Appends one row, writing a row group when it is full.
    pub fn row(&mut self, cells: &[Cell]) -> Result<()> {
        for (b, c) in self.buffers.iter_mut().zip(cells) {
            b.push(c);
        }
        self.rows += 1;
        if self.rows == ROW_GROUP {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes the buffered rows as one row group.
    fn flush(&mut self) -> Result<()> {
        if self.rows == 0 {
            return Ok(());
        }
        let mut group = self
            .writer
            .next_row_group()
            .context("starting a Parquet row group")?;
        for b in &mut self.buffers {
            let Some(mut col) = group.next_column().context("Parquet column")? else {
                break;
            };
            let written = match b {
                Buffer::Int(v) => col.typed::<Int64Type>().write_batch(v, None, None),
                Buffer::Seconds(v) => col.typed::<DoubleType>().write_batch(v, None, None),
                Buffer::Float(v, d) => col.typed::<DoubleType>().write_batch(v, Some(d), None),
                Buffer::Bool(v, d) => col.typed::<BoolType>().write_batch(v, Some(d), None),
                Buffer::Text(v, d) => col.typed::<ByteArrayType>().write_batch(v, Some(d), None),
            };
            written.context("writing a Parquet column")?;
            col.close().context("closing a Parquet column")?;
            b.clear();
        }
        group.close().context("closing a Parquet row group")?;
        self.rows = 0;
        Ok(())
    }

    /// Writes the last row group and the footer; returns the output.
    pub fn finish(mut self) -> Result<W> {
        self.flush()?;
        self.writer
            .into_inner()
            .context("finishing the Parquet file")
    }
}
