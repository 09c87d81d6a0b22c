//! Parquet tables read into plain columns: numbers (any numeric type, as a
//! scalar or a list per row) flattened to `f64`, strings, lists of strings and
//! image bytes, with every null, ragged row or wrong type named.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float16Type, Float32Type, Float64Type, Int8Type, Int16Type, Int32Type, Int64Type, UInt8Type,
    UInt16Type, UInt32Type, UInt64Type,
};
use arrow_array::{Array, ArrayRef};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::LeRobotError;

/// One column's values.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Column {
    /// `width` numbers per row, flattened (booleans are 0 and 1).
    Numbers {
        width: usize,
        data: Vec<f64>,
    },
    Strings(Vec<String>),
    StringLists(Vec<Vec<String>>),
    /// Encoded images (a struct with a `bytes` field, as `datasets.Image` stores them).
    Images(Vec<Vec<u8>>),
}

/// The columns of one Parquet file that were asked for.
#[derive(Debug)]
pub(super) struct Table {
    pub path: PathBuf,
    pub rows: usize,
    pub columns: BTreeMap<String, Column>,
}

impl Table {
    /// Reads the columns named in `wanted` that the file has (`names()` says which).
    pub fn read(path: &Path, wanted: &[&str]) -> Result<Self, LeRobotError> {
        let file = File::open(path).map_err(|cause| {
            if cause.kind() == std::io::ErrorKind::NotFound {
                LeRobotError::invalid(path, "file", "a Parquet file the dataset's metadata names")
            } else {
                LeRobotError::Io {
                    path: path.to_path_buf(),
                    cause,
                }
            }
        })?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(LeRobotError::parquet(path))?;
        let schema = builder.schema().clone();
        let roots: Vec<usize> = wanted
            .iter()
            .filter_map(|w| schema.index_of(w).ok())
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_projection(mask)
            .build()
            .map_err(LeRobotError::parquet(path))?;
        let mut table = Table {
            path: path.to_path_buf(),
            rows: 0,
            columns: BTreeMap::new(),
        };
        for batch in reader {
            let batch = batch.map_err(|e| LeRobotError::Parquet {
                path: path.to_path_buf(),
                cause: e.into(),
            })?;
            for (field, array) in batch.schema().fields().iter().zip(batch.columns()) {
                let col = column_of(array, field.name(), path)?;
                match table.columns.get_mut(field.name()) {
                    None => {
                        table.columns.insert(field.name().clone(), col);
                    }
                    Some(existing) => append(existing, col, field.name(), path)?,
                }
            }
            table.rows += batch.num_rows();
        }
        Ok(table)
    }

    pub fn has(&self, name: &str) -> bool {
        self.columns.contains_key(name)
    }

    fn missing(&self, name: &str, what: &str) -> LeRobotError {
        let known: Vec<&str> = self.columns.keys().map(String::as_str).collect();
        LeRobotError::invalid(
            &self.path,
            name,
            format!("a column of {what} (columns read: {})", known.join(", ")),
        )
    }

    /// A numeric column: its width and its values flattened.
    pub fn numbers(&self, name: &str) -> Result<(usize, &[f64]), LeRobotError> {
        match self.columns.get(name) {
            Some(Column::Numbers { width, data }) => Ok((*width, data)),
            Some(_) => Err(LeRobotError::invalid(&self.path, name, "numbers")),
            None => Err(self.missing(name, "numbers")),
        }
    }

    /// A column of whole numbers, one per row.
    pub fn indices(&self, name: &str) -> Result<Vec<i64>, LeRobotError> {
        let (width, data) = self.numbers(name)?;
        if width != 1 {
            return Err(LeRobotError::invalid(
                &self.path,
                name,
                format!("one number per row, found {width}"),
            ));
        }
        data.iter()
            .enumerate()
            .map(|(row, &x)| {
                if x.fract() == 0.0 && x.abs() < 9.0e15 {
                    Ok(x as i64)
                } else {
                    Err(LeRobotError::invalid(
                        &self.path,
                        format!("{name}[row {row}]"),
                        format!("a whole number, found {x}"),
                    ))
                }
            })
            .collect()
    }

    pub fn strings(&self, name: &str) -> Result<&[String], LeRobotError> {
        match self.columns.get(name) {
            Some(Column::Strings(s)) => Ok(s),
            Some(_) => Err(LeRobotError::invalid(&self.path, name, "strings")),
            None => Err(self.missing(name, "strings")),
        }
    }

    pub fn string_lists(&self, name: &str) -> Result<&[Vec<String>], LeRobotError> {
        match self.columns.get(name) {
            Some(Column::StringLists(s)) => Ok(s),
            Some(_) => Err(LeRobotError::invalid(&self.path, name, "lists of strings")),
            None => Err(self.missing(name, "lists of strings")),
        }
    }

    pub fn images(&self, name: &str) -> Result<&[Vec<u8>], LeRobotError> {
        match self.columns.get(name) {
            Some(Column::Images(s)) => Ok(s),
            Some(_) => Err(LeRobotError::invalid(
                &self.path,
                name,
                "images (a struct with `bytes`)",
            )),
            None => Err(self.missing(name, "images")),
        }
    }
}

fn append(into: &mut Column, more: Column, name: &str, path: &Path) -> Result<(), LeRobotError> {
    match (into, more) {
        (Column::Numbers { width, data }, Column::Numbers { width: w, data: d }) if *width == w => {
            data.extend(d);
        }
        (Column::Strings(a), Column::Strings(b)) => a.extend(b),
        (Column::StringLists(a), Column::StringLists(b)) => a.extend(b),
        (Column::Images(a), Column::Images(b)) => a.extend(b),
        _ => {
            return Err(LeRobotError::invalid(
                path,
                name,
                "the same type and width in every row group",
            ));
        }
    }
    Ok(())
}

fn column_of(array: &ArrayRef, name: &str, path: &Path) -> Result<Column, LeRobotError> {
    if let Some(row) = first_null(array.as_ref()) {
        return Err(LeRobotError::invalid(
            path,
            format!("{name}[row {row}]"),
            "a value (found null)",
        ));
    }
    let bad_type = || {
        LeRobotError::invalid(
            path,
            name,
            format!(
                "numbers, lists of numbers, strings or images, found {}",
                array.data_type()
            ),
        )
    };
    match array.data_type() {
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => Ok(Column::Strings(
            strings(array.as_ref()).ok_or_else(bad_type)?,
        )),
        DataType::Struct(fields) if fields.iter().any(|f| f.name() == "bytes") => {
            let s = array.as_struct();
            let bytes = s.column_by_name("bytes").ok_or_else(bad_type)?;
            let out = match bytes.data_type() {
                DataType::Binary => bytes
                    .as_binary::<i32>()
                    .iter()
                    .map(|b| b.unwrap_or_default().to_vec())
                    .collect(),
                DataType::LargeBinary => bytes
                    .as_binary::<i64>()
                    .iter()
                    .map(|b| b.unwrap_or_default().to_vec())
                    .collect(),
                _ => return Err(bad_type()),
            };
            Ok(Column::Images(out))
        }
        DataType::FixedSizeList(_, _) | DataType::List(_) | DataType::LargeList(_) => {
            let rows = array.len();
            let item = |i: usize| -> ArrayRef {
                match array.data_type() {
                    DataType::FixedSizeList(_, _) => array.as_fixed_size_list().value(i),
                    DataType::List(_) => array.as_list::<i32>().value(i),
                    _ => array.as_list::<i64>().value(i),
                }
            };
            if rows == 0 {
                return Ok(Column::Numbers {
                    width: 0,
                    data: Vec::new(),
                });
            }
            let first = item(0);
            if matches!(
                first.data_type(),
                DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
            ) {
                let mut out = Vec::with_capacity(rows);
                for i in 0..rows {
                    out.push(strings(item(i).as_ref()).ok_or_else(bad_type)?);
                }
                return Ok(Column::StringLists(out));
            }
            let width = first.len();
            let mut data = Vec::with_capacity(rows * width);
            for i in 0..rows {
                let row = item(i);
                if let Some(k) = first_null(row.as_ref()) {
                    return Err(LeRobotError::invalid(
                        path,
                        format!("{name}[row {i}][{k}]"),
                        "a number (found null)",
                    ));
                }
                if row.len() != width {
                    return Err(LeRobotError::invalid(
                        path,
                        format!("{name}[row {i}]"),
                        format!("{width} values like row 0, found {}", row.len()),
                    ));
                }
                if !numbers(row.as_ref(), &mut data) {
                    return Err(bad_type());
                }
            }
            Ok(Column::Numbers { width, data })
        }
        _ => {
            let mut data = Vec::with_capacity(array.len());
            if numbers(array.as_ref(), &mut data) {
                Ok(Column::Numbers { width: 1, data })
            } else {
                Err(bad_type())
            }
        }
    }
}

fn first_null(array: &dyn Array) -> Option<usize> {
    if array.null_count() == 0 {
        return None;
    }
    (0..array.len()).find(|&i| array.is_null(i))
}

fn strings(array: &dyn Array) -> Option<Vec<String>> {
    let owned = |it: &mut dyn Iterator<Item = Option<&str>>| -> Vec<String> {
        it.map(|s| s.unwrap_or_default().to_string()).collect()
    };
    match array.data_type() {
        DataType::Utf8 => Some(owned(&mut array.as_string::<i32>().iter())),
        DataType::LargeUtf8 => Some(owned(&mut array.as_string::<i64>().iter())),
        DataType::Utf8View => Some(owned(&mut array.as_string_view().iter())),
        _ => None,
    }
}

/// Appends a flat numeric or boolean array's values; false for other types.
fn numbers(array: &dyn Array, out: &mut Vec<f64>) -> bool {
    macro_rules! extend {
        ($t:ty) => {
            out.extend(
                array
                    .as_primitive::<$t>()
                    .values()
                    .iter()
                    .map(|&v| v as f64),
            )
        };
    }
    match array.data_type() {
        DataType::Float64 => out.extend_from_slice(array.as_primitive::<Float64Type>().values()),
        DataType::Float32 => extend!(Float32Type),
        DataType::Float16 => out.extend(
            array
                .as_primitive::<Float16Type>()
                .values()
                .iter()
                .map(|v| v.to_f64()),
        ),
        DataType::Int64 => extend!(Int64Type),
        DataType::Int32 => extend!(Int32Type),
        DataType::Int16 => extend!(Int16Type),
        DataType::Int8 => extend!(Int8Type),
        DataType::UInt64 => extend!(UInt64Type),
        DataType::UInt32 => extend!(UInt32Type),
        DataType::UInt16 => extend!(UInt16Type),
        DataType::UInt8 => extend!(UInt8Type),
        DataType::Boolean => out.extend(
            array
                .as_boolean()
                .iter()
                .map(|b| if b == Some(true) { 1.0 } else { 0.0 }),
        ),
        _ => return false,
    }
    true
}
