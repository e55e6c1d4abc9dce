//! Parquet files as Arrow columns: reading the columns LeRobot writes (with
//! the types each of its versions uses) and writing them as native LeRobot does.

use anyhow::{bail, Context, Result};
use arrow_array::builder::{FixedSizeListBuilder, Float32Builder, ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::path::Path;
use std::sync::Arc;

/// Every row of a Parquet file, as one batch.
pub fn read_parquet(path: &Path) -> Result<RecordBatch> {
    let file = std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a Parquet file", path.display()))?
        .with_batch_size(1 << 16)
        .build()?;
    let schema = arrow_array::RecordBatchReader::schema(&reader);
    let batches: Vec<RecordBatch> = reader.collect::<Result<_, _>>().with_context(|| format!("{}: unreadable rows", path.display()))?;
    arrow_select::concat::concat_batches(&schema, &batches).with_context(|| format!("{}", path.display()))
}

/// A column of `batch` by name, or an error naming the file and what it has.
pub fn column<'a>(batch: &'a RecordBatch, name: &str, file: &Path) -> Result<&'a ArrayRef> {
    batch.column_by_name(name).with_context(|| {
        let names: Vec<String> = batch.schema().fields().iter().map(|f| f.name().clone()).collect();
        format!("{}: no column `{name}` (it has {})", file.display(), names.join(", "))
    })
}

/// Integers of any width (LeRobot writes int64; pandas may narrow).
pub fn ints(a: &ArrayRef, what: &str) -> Result<Vec<i64>> {
    let cast = arrow_cast::cast(a, &DataType::Int64).with_context(|| format!("{what}: not integers ({})", a.data_type()))?;
    Ok(cast.as_primitive::<Int64Type>().iter().map(|v| v.unwrap_or(0)).collect())
}

/// Floats of any width.
pub fn floats(a: &ArrayRef, what: &str) -> Result<Vec<f64>> {
    let cast = arrow_cast::cast(a, &DataType::Float64).with_context(|| format!("{what}: not numbers ({})", a.data_type()))?;
    Ok(cast.as_primitive::<Float64Type>().iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

/// A vector column (`fixed_size_list<float>[n]` as LeRobot writes it, or a
/// `list` as pandas rewrites it) as rows of `dims` floats, flattened.
pub fn vectors(a: &ArrayRef, dims: usize, what: &str) -> Result<Vec<f32>> {
    let values = match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            if *n as usize != dims {
                bail!("{what}: rows of {n} values, info.json says {dims}");
            }
            a.as_fixed_size_list().values().clone()
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            if l.iter().any(|row| row.is_none_or(|r| r.len() != dims)) {
                bail!("{what}: a row without {dims} values");
            }
            l.values().clone()
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            if l.iter().any(|row| row.is_none_or(|r| r.len() != dims)) {
                bail!("{what}: a row without {dims} values");
            }
            l.values().clone()
        }
        other => bail!("{what}: a {other} column, not a list of numbers"),
    };
    let cast = arrow_cast::cast(&values, &DataType::Float32).with_context(|| format!("{what}: values are not numbers"))?;
    Ok(cast.as_primitive::<Float32Type>().values().to_vec())
}

/// A string column (utf8 or large utf8).
pub fn strings(a: &ArrayRef, what: &str) -> Result<Vec<String>> {
    let cast = arrow_cast::cast(a, &DataType::Utf8).with_context(|| format!("{what}: not text ({})", a.data_type()))?;
    Ok(cast.as_string::<i32>().iter().map(|s| s.unwrap_or("").to_string()).collect())
}

/// The first string of each row of a `list<string>` column (an episode's tasks).
pub fn first_strings(a: &ArrayRef, what: &str) -> Result<Vec<String>> {
    let rows: Vec<Option<ArrayRef>> = match a.data_type() {
        DataType::List(_) => a.as_list::<i32>().iter().collect(),
        DataType::LargeList(_) => a.as_list::<i64>().iter().collect(),
        other => bail!("{what}: a {other} column, not a list of task strings"),
    };
    rows.into_iter()
        .map(|r| {
            let r = r.with_context(|| format!("{what}: an episode without tasks"))?;
            strings(&r, what)?.into_iter().next().with_context(|| format!("{what}: an episode without tasks"))
        })
        .collect()
}

/// The encoded bytes of an `image` column (`struct<bytes: binary, path: string>`).
pub fn image_bytes(a: &ArrayRef, what: &str) -> Result<Vec<Vec<u8>>> {
    let DataType::Struct(_) = a.data_type() else { bail!("{what}: a {} column, not LeRobot's image struct", a.data_type()) };
    let s = a.as_struct();
    let bytes = s.column_by_name("bytes").with_context(|| format!("{what}: an image struct without `bytes`"))?;
    let bytes = arrow_cast::cast(bytes, &DataType::LargeBinary)?;
    bytes
        .as_binary::<i64>()
        .iter()
        .map(|b| b.map(<[u8]>::to_vec).with_context(|| format!("{what}: an image stored only as a path, not inlined")))
        .collect()
}

pub fn int_column(v: impl IntoIterator<Item = i64>) -> ArrayRef {
    Arc::new(arrow_array::Int64Array::from_iter_values(v))
}

pub fn float_column(v: impl IntoIterator<Item = f32>) -> ArrayRef {
    Arc::new(arrow_array::Float32Array::from_iter_values(v))
}

pub fn double_column(v: impl IntoIterator<Item = f64>) -> ArrayRef {
    Arc::new(arrow_array::Float64Array::from_iter_values(v))
}

pub fn bool_column(v: impl IntoIterator<Item = bool>) -> ArrayRef {
    Arc::new(arrow_array::BooleanArray::from(v.into_iter().collect::<Vec<_>>()))
}

pub fn string_column<'a>(v: impl IntoIterator<Item = &'a str>) -> ArrayRef {
    Arc::new(arrow_array::StringArray::from_iter_values(v))
}

/// `fixed_size_list<float>[dims]`, as LeRobot writes vectors.
pub fn vector_column(flat: &[f32], dims: usize) -> ArrayRef {
    let mut b = FixedSizeListBuilder::new(Float32Builder::with_capacity(flat.len()), dims as i32);
    for row in flat.chunks(dims) {
        b.values().append_slice(row);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// `list<string>` with one string per row.
pub fn string_list_column<'a>(v: impl IntoIterator<Item = &'a str>) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for s in v {
        b.values().append_value(s);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// Writes `columns` as one Snappy-compressed Parquet file (atomically), with
/// `metadata` in the schema (pandas' index description for tasks.parquet).
pub fn write_parquet(path: &Path, columns: Vec<(&str, ArrayRef)>, metadata: Option<(&str, String)>) -> Result<()> {
    let batch = RecordBatch::try_from_iter(columns)?;
    let schema = match metadata {
        Some((k, v)) => Arc::new(batch.schema().as_ref().clone().with_metadata(std::collections::BTreeMap::from([(k.to_string(), v)]))),
        None => batch.schema(),
    };
    let batch = batch.with_schema(schema.clone())?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    vpdd_data::atomic::write_with(path, |file| {
        let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(std::io::Error::other)?;
        w.write(&batch).map_err(std::io::Error::other)?;
        w.close().map_err(std::io::Error::other)?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write", path.display()))
}
