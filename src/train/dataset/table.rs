//! Parquet access shared by the metadata and data readers: projections, typed field access, image structs.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use parquet::schema::types::Type as SchemaType;

pub(super) fn open_parquet(path: &Path) -> Result<SerializedFileReader<File>> {
    let file = File::open(path).map_err(|e| anyhow!("opening {}: {e}", path.display()))?;
    SerializedFileReader::new(file).map_err(|e| anyhow!("{}: not a parquet file: {e}", path.display()))
}

pub(super) fn has_column(reader: &SerializedFileReader<File>, name: &str) -> bool {
    reader.metadata().file_metadata().schema().get_fields().iter().any(|f| f.name() == name)
}

pub(super) fn missing_column(file: &Path, name: &str) -> anyhow::Error {
    anyhow!("{}: missing column {name:?}", file.display())
}

/// A projection of the file schema onto the top-level `columns` (each must exist).
pub(super) fn projection(reader: &SerializedFileReader<File>, columns: &[&str], file: &Path) -> Result<SchemaType> {
    let schema = reader.metadata().file_metadata().schema();
    let fields = columns
        .iter()
        .map(|name| {
            schema.get_fields().iter().find(|f| f.name() == *name).cloned().ok_or_else(|| {
                let have: Vec<&str> = schema.get_fields().iter().map(|f| f.name()).collect();
                anyhow!("{}: missing column {name:?}; its columns are {have:?}", file.display())
            })
        })
        .collect::<Result<Vec<_>>>()?;
    SchemaType::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .with_context(|| format!("{}: building a column projection", file.display()))
}

/// Every row of a small (metadata) file, projected onto `required` columns and those of `optional` it has.
pub(super) fn read_table(file: &Path, required: &[&str], optional: &[&str]) -> Result<Vec<Row>> {
    let reader = open_parquet(file)?;
    let mut names = required.to_vec();
    names.extend(optional.iter().filter(|name| has_column(&reader, name)));
    let projection = projection(&reader, &names, file)?;
    let rows = reader.get_row_iter(Some(projection)).with_context(|| format!("{}: reading rows", file.display()))?;
    rows.enumerate().map(|(i, row)| row.with_context(|| format!("{}: reading row {i}", file.display()))).collect()
}

pub(super) fn column<'r>(row: &'r Row, name: &str) -> Option<&'r Field> {
    row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f)
}

/// Column `name` of `row` of `file` as an integer, or an error naming both.
pub(super) fn int_column(row: &Row, name: &str, file: &Path, index: usize) -> Result<i64> {
    let field = column(row, name).ok_or_else(|| missing_column(file, name))?;
    field_i64(field).ok_or_else(|| {
        anyhow!("{}: column {name:?}, row {index}: expected an integer, got {}", file.display(), short(field))
    })
}

/// Column `name` of `row` of `file` as a non-negative integer.
pub(super) fn index_column(row: &Row, name: &str, file: &Path, index: usize) -> Result<usize> {
    let v = int_column(row, name, file, index)?;
    usize::try_from(v).map_err(|_| anyhow!("{}: column {name:?}, row {index}: {v} is negative", file.display()))
}

pub(super) fn field_f64(field: &Field) -> Option<f64> {
    Some(match field {
        Field::Float(v) => *v as f64,
        Field::Double(v) => *v,
        Field::Float16(v) => v.to_f64(),
        Field::ListInternal(l) if l.len() == 1 => return field_f64(&l.elements()[0]),
        other => return field_i64(other).map(|v| v as f64),
    })
}

pub(super) fn field_i64(field: &Field) -> Option<i64> {
    Some(match field {
        Field::Byte(v) => *v as i64,
        Field::Short(v) => *v as i64,
        Field::Int(v) => *v as i64,
        Field::Long(v) => *v,
        Field::UByte(v) => *v as i64,
        Field::UShort(v) => *v as i64,
        Field::UInt(v) => *v as i64,
        Field::ULong(v) => i64::try_from(*v).ok()?,
        Field::ListInternal(l) if l.len() == 1 => return field_i64(&l.elements()[0]),
        _ => return None,
    })
}

fn float_value(field: &Field) -> std::result::Result<f32, String> {
    match field {
        Field::Float(x) => Ok(*x),
        Field::Double(x) => Ok(*x as f32),
        Field::Float16(x) => Ok(x.to_f32()),
        other => Err(format!("expected float values, got {}", short(other))),
    }
}

/// A float vector of `dim` values: a list, or (LeRobot's shape-[1] features) a plain scalar when `dim` is 1.
pub(super) fn field_vector(field: &Field, dim: usize) -> std::result::Result<Vec<f32>, String> {
    let Field::ListInternal(list) = field else {
        return match dim {
            1 => float_value(field).map(|v| vec![v]),
            _ => Err(format!("expected a list of {dim} floats, got {}", short(field))),
        };
    };
    if list.len() != dim {
        return Err(format!("expected {dim} values, got {}", list.len()));
    }
    list.elements().iter().map(float_value).collect()
}

/// An HF `datasets.Image` value: the embedded bytes, or the file its `path` names; None when null.
pub(super) fn image_bytes(field: &Field, root: &Path, parquet_dir: Option<&Path>) -> Result<Option<Vec<u8>>> {
    match field {
        Field::Null => Ok(None),
        Field::Bytes(b) => Ok(Some(b.data().to_vec())),
        Field::Group(row) => {
            let mut path = None;
            for (name, value) in row.get_column_iter() {
                match (name.as_str(), value) {
                    ("bytes", Field::Bytes(b)) if !b.data().is_empty() => return Ok(Some(b.data().to_vec())),
                    ("path", Field::Str(p)) if !p.is_empty() => path = Some(p.clone()),
                    _ => {}
                }
            }
            // Not embedded: `path` points at a file (relative to the dataset root or the parquet file).
            let Some(path) = path else { return Ok(None) };
            let candidates = [Some(PathBuf::from(&path)), Some(root.join(&path)), parquet_dir.map(|d| d.join(&path))];
            for c in candidates.into_iter().flatten() {
                if c.is_file() {
                    return std::fs::read(&c).map(Some).with_context(|| format!("reading {}", c.display()));
                }
            }
            bail!("image has no bytes and its path {path:?} does not exist")
        }
        other => bail!("expected an image struct {{bytes, path}}, got {}", short(other)),
    }
}

pub(super) fn short(field: &Field) -> String {
    let s = field.to_string();
    if s.len() > 80 {
        format!("{}...", &s[..s.char_indices().nth(77).map_or(s.len(), |(i, _)| i)])
    } else {
        s
    }
}
