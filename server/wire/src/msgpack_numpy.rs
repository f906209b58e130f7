//! msgpack-numpy, the array encoding of the openpi ecosystem
//! (`shared/reference/openpi-protocol.md`): an ndarray is a msgpack map whose
//! keys are msgpack `bin` — `__ndarray__: true`, `data: <C-order bytes>`,
//! `dtype: "<f4" | "|u1" | …`, `shape: [ints]` — and a numpy scalar is
//! `{__npgeneric__: true, data, dtype}`. The decoder also accepts `str` keys.
//!
//! Decoding is bounded in memory. [`from_bytes`] first walks the message
//! without allocating and refuses one of more than [`MAX_VALUES`] values or
//! deeper than [`MAX_DEPTH`]; then it builds a borrowed [`ValueRef`] tree, so
//! strings and `bin` payloads (the pixels) stay in the request's buffer and
//! are copied only where a decoder keeps them. A body of millions of small
//! msgpack integers would otherwise cost a 32-byte tree node per byte.

use rmpv::{Value, ValueRef};

/// Most values (scalars, strings, containers, and every element) one
/// message may hold. openpi frames hold a few dozen; arrays of pixels or
/// numbers belong in msgpack-numpy `bin` payloads, which count as one.
pub const MAX_VALUES: usize = 1 << 16;

/// Deepest nesting of arrays and maps one message may hold.
pub const MAX_DEPTH: usize = 32;

/// A decoded array: C-order elements converted to the kind requested.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Shape.
    pub shape: Vec<usize>,
    /// numpy dtype string as sent.
    pub dtype: String,
    /// Raw C-order bytes.
    pub data: Vec<u8>,
}

/// Why a value is not a usable array.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ArrayError(pub String);

fn key_is(k: &ValueRef<'_>, name: &str) -> bool {
    match k {
        ValueRef::Binary(b) => *b == name.as_bytes(),
        ValueRef::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// A map's entries; `None` for any other value.
pub fn as_map<'v, 'a>(v: &'v ValueRef<'a>) -> Option<&'v [(ValueRef<'a>, ValueRef<'a>)]> {
    match v {
        ValueRef::Map(m) => Some(m),
        _ => None,
    }
}

/// Looks `name` up in a msgpack map with `bin` or `str` keys.
pub fn get<'v, 'a>(
    map: &'v [(ValueRef<'a>, ValueRef<'a>)],
    name: &str,
) -> Option<&'v ValueRef<'a>> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

/// Whether `v` is an ndarray map.
pub fn is_ndarray(v: &ValueRef<'_>) -> bool {
    as_map(v).is_some_and(|m| get(m, "__ndarray__").is_some())
}

/// A string or UTF-8 `bin` value as text.
pub fn text<'a>(v: &ValueRef<'a>) -> Option<&'a str> {
    match v {
        ValueRef::String(s) => s.into_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// A number (integer or float) as f64.
pub fn as_f64(v: &ValueRef<'_>) -> Option<f64> {
    match v {
        ValueRef::F32(f) => Some(f64::from(*f)),
        ValueRef::F64(f) => Some(*f),
        ValueRef::Integer(n) => n.as_f64(),
        _ => None,
    }
}

/// What kind of msgpack value `v` is, for messages.
pub fn kind(v: &ValueRef<'_>) -> &'static str {
    match v {
        ValueRef::Nil => "nil",
        ValueRef::Boolean(_) => "a boolean",
        ValueRef::Integer(_) => "an integer",
        ValueRef::F32(_) | ValueRef::F64(_) => "a float",
        ValueRef::String(_) => "a string",
        ValueRef::Binary(_) => "bytes",
        ValueRef::Array(_) => "an array",
        ValueRef::Map(_) => "a map",
        ValueRef::Ext(..) => "an extension value",
    }
}

fn element_size(dtype: &str) -> Result<usize, ArrayError> {
    let kind = dtype.trim_start_matches(['<', '>', '|', '=']);
    // Checked before slicing: a byte offset into a non-ASCII string may fall
    // inside a character (found by the msgpack_numpy fuzz target).
    if !kind.is_ascii() {
        return Err(ArrayError(format!(
            "dtype `{dtype}` is not a numeric numpy dtype"
        )));
    }
    let (k, n) = kind.split_at(1.min(kind.len()));
    if matches!(k, "V" | "O" | "c" | "U" | "S" | "M" | "m") {
        return Err(ArrayError(format!("dtype `{dtype}` is not supported")));
    }
    n.parse::<usize>()
        .ok()
        .filter(|n| [1, 2, 4, 8].contains(n))
        .ok_or_else(|| ArrayError(format!("dtype `{dtype}` is not a numeric numpy dtype")))
}

/// Decodes an ndarray map. `field` names the value in errors.
pub fn decode(field: &str, v: &ValueRef<'_>) -> Result<NdArray, ArrayError> {
    let m = match as_map(v) {
        Some(m) if get(m, "__ndarray__").is_some() => m,
        _ => {
            return Err(ArrayError(format!(
                "{field}: expected a numpy array (msgpack-numpy map)"
            )))
        }
    };
    let data = match get(m, "data") {
        Some(ValueRef::Binary(b)) => *b,
        _ => return Err(ArrayError(format!("{field}: array `data` must be bytes"))),
    };
    let dtype = match get(m, "dtype") {
        Some(ValueRef::String(s)) => s.as_str().unwrap_or("").to_string(),
        _ => {
            return Err(ArrayError(format!(
                "{field}: array `dtype` must be a string"
            )))
        }
    };
    let shape = match get(m, "shape") {
        Some(ValueRef::Array(a)) => a
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| {
                ArrayError(format!(
                    "{field}: array `shape` must hold non-negative integers"
                ))
            })?,
        _ => return Err(ArrayError(format!("{field}: array `shape` must be a list"))),
    };
    let size = element_size(&dtype).map_err(|e| ArrayError(format!("{field}: {}", e.0)))?;
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if count.and_then(|c| c.checked_mul(size)) != Some(data.len()) {
        return Err(ArrayError(format!(
            "{field}: {} bytes of data do not fill shape {shape:?} of dtype {dtype}",
            data.len()
        )));
    }
    if dtype.starts_with('>') && size > 1 {
        return Err(ArrayError(format!(
            "{field}: big-endian dtype `{dtype}` is not supported"
        )));
    }
    Ok(NdArray {
        shape,
        dtype,
        data: data.to_vec(),
    })
}

impl NdArray {
    /// The elements as f32 (from f2/f4/f8 or any integer dtype).
    pub fn to_f32(&self, field: &str) -> Result<Vec<f32>, ArrayError> {
        let kind = self.dtype.trim_start_matches(['<', '>', '|', '=']);
        let d = &self.data;
        Ok(match kind {
            "f4" => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            "f8" => d
                .chunks_exact(8)
                .map(|c| {
                    f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            "f2" => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            "u1" => d.iter().map(|&b| f32::from(b)).collect(),
            "i1" => d.iter().map(|&b| f32::from(b as i8)).collect(),
            "i4" => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
                .collect(),
            "i8" => d
                .chunks_exact(8)
                .map(|c| {
                    i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            _ => {
                return Err(ArrayError(format!(
                    "{field}: dtype `{}` cannot be read as numbers",
                    self.dtype
                )))
            }
        })
    }

    /// The bytes, if the dtype is uint8.
    pub fn into_u8(self, field: &str) -> Result<Vec<u8>, ArrayError> {
        if self.dtype.trim_start_matches(['<', '>', '|', '=']) != "u1" {
            return Err(ArrayError(format!(
                "{field}: dtype is `{}`, expected uint8 (`|u1`)",
                self.dtype
            )));
        }
        Ok(self.data)
    }
}

/// Numbers as f32 from a 1-D (or 0-D) numpy array, a list of numbers, or a
/// single number: how both the HTTP msgpack body and openpi frames send
/// vectors such as the proprio state.
pub fn numbers(field: &str, v: &ValueRef<'_>) -> Result<Vec<f32>, ArrayError> {
    if is_ndarray(v) {
        let a = decode(field, v)?;
        if a.shape.len() > 1 {
            return Err(ArrayError(format!(
                "{field}: expected a 1-D array, got shape {:?}",
                a.shape
            )));
        }
        return a.to_f32(field);
    }
    let one = |i: Option<usize>, x: &ValueRef<'_>| match x {
        ValueRef::F32(f) => Ok(*f),
        ValueRef::F64(f) => Ok(*f as f32),
        ValueRef::Integer(n) => n
            .as_f64()
            .map(|f| f as f32)
            .ok_or_else(|| ArrayError(format!("{field}: integer out of range"))),
        _ => Err(ArrayError(match i {
            Some(i) => format!("{field}[{i}]: expected a number"),
            None => format!("{field}: expected a numpy array or a list of numbers"),
        })),
    };
    match v {
        ValueRef::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, x)| one(Some(i), x))
            .collect(),
        other => one(None, other).map(|f| vec![f]),
    }
}

fn bin_key(k: &str) -> Value {
    Value::Binary(k.as_bytes().to_vec())
}

fn ndarray(shape: &[usize], dtype: &str, data: Vec<u8>) -> Value {
    Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(data)),
        (bin_key("dtype"), Value::from(dtype)),
        (
            bin_key("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A 2-D array of numbers, row-major, and its row length: a float
/// msgpack-numpy array of shape `[rows, width]`, or a list of equally long
/// lists of numbers. Errors name `field` and the row.
pub fn matrix(field: &str, v: &ValueRef<'_>) -> Result<(Vec<f32>, usize), ArrayError> {
    if is_ndarray(v) {
        let a = decode(field, v)?;
        let &[_, width] = a.shape.as_slice() else {
            return Err(ArrayError(format!(
                "{field}: expected a 2-D array [rows, action_dim], got shape {:?}",
                a.shape
            )));
        };
        return Ok((a.to_f32(field)?, width));
    }
    let ValueRef::Array(rows) = v else {
        return Err(ArrayError(format!(
            "{field}: expected a 2-D numpy array or a list of rows, got {}",
            kind(v)
        )));
    };
    let rows = rows
        .iter()
        .enumerate()
        .map(|(i, row)| numbers(&format!("{field}[{i}]"), row))
        .collect::<Result<Vec<_>, _>>()?;
    flatten_rows(field, rows)
}

/// Rows of numbers flattened row-major, with their common length; a row
/// of another length is an error naming it (`field[i]`).
pub fn flatten_rows(field: &str, rows: Vec<Vec<f32>>) -> Result<(Vec<f32>, usize), ArrayError> {
    let width = rows.first().map_or(0, Vec::len);
    if let Some(i) = rows.iter().position(|r| r.len() != width) {
        return Err(ArrayError(format!(
            "{field}[{i}]: has {} values, row 0 has {width}",
            rows[i].len()
        )));
    }
    Ok((rows.into_iter().flatten().collect(), width))
}

/// Encodes a float32 C-order array as an ndarray map with `bin` keys.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Value {
    ndarray(
        shape,
        "<f4",
        values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

/// Encodes a uint8 C-order array (an image) as an ndarray map with `bin`
/// keys, as openpi's `msgpack_numpy` writes it.
pub fn encode_u8(shape: &[usize], data: Vec<u8>) -> Value {
    ndarray(shape, "|u1", data)
}

/// msgpack bytes of a value.
pub fn to_bytes(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// Parses msgpack bytes into a tree that borrows `bytes`; trailing bytes,
/// more than [`MAX_VALUES`] values or nesting deeper than [`MAX_DEPTH`] are
/// errors, found before anything is allocated.
pub fn from_bytes(bytes: &[u8]) -> Result<ValueRef<'_>, ArrayError> {
    let mut budget = MAX_VALUES;
    let end = scan(bytes, 0, MAX_DEPTH, &mut budget)?;
    if end != bytes.len() {
        return Err(ArrayError(
            "malformed msgpack: trailing bytes after the message".into(),
        ));
    }
    let mut rd = bytes;
    rmpv::decode::read_value_ref(&mut rd).map_err(|e| ArrayError(format!("malformed msgpack: {e}")))
}

fn truncated() -> ArrayError {
    ArrayError("malformed msgpack: the message ends inside a value".into())
}

/// Reads an `n`-byte big-endian length at `at`.
fn length(bytes: &[u8], at: usize, n: usize) -> Result<usize, ArrayError> {
    let b = bytes.get(at..at + n).ok_or_else(truncated)?;
    Ok(b.iter().fold(0usize, |a, &x| (a << 8) | usize::from(x)))
}

/// Walks the value at `at` without allocating and returns where it ends,
/// counting every value against `budget`.
fn scan(bytes: &[u8], at: usize, depth: usize, budget: &mut usize) -> Result<usize, ArrayError> {
    use rmp::Marker as M;
    *budget = budget.checked_sub(1).ok_or_else(|| {
        ArrayError(format!(
            "message: more than {MAX_VALUES} msgpack values; send arrays as msgpack-numpy bytes"
        ))
    })?;
    let b = *bytes.get(at).ok_or_else(truncated)?;
    let p = at + 1;
    // (bytes of payload, elements that follow) after a header of `h` bytes.
    let skip = |h: usize, len: usize| -> Result<usize, ArrayError> {
        let end = p
            .checked_add(h)
            .and_then(|x| x.checked_add(len))
            .ok_or_else(truncated)?;
        if end > bytes.len() {
            return Err(truncated());
        }
        Ok(end)
    };
    let (mut next, items) = match M::from_u8(b) {
        M::Null | M::True | M::False | M::FixPos(_) | M::FixNeg(_) => (p, 0),
        M::U8 | M::I8 => (skip(1, 0)?, 0),
        M::U16 | M::I16 => (skip(2, 0)?, 0),
        M::U32 | M::I32 | M::F32 => (skip(4, 0)?, 0),
        M::U64 | M::I64 | M::F64 => (skip(8, 0)?, 0),
        M::FixStr(n) => (skip(0, usize::from(n))?, 0),
        M::Str8 | M::Bin8 => (skip(1, length(bytes, p, 1)?)?, 0),
        M::Str16 | M::Bin16 => (skip(2, length(bytes, p, 2)?)?, 0),
        M::Str32 | M::Bin32 => (skip(4, length(bytes, p, 4)?)?, 0),
        M::FixExt1 => (skip(1, 1)?, 0),
        M::FixExt2 => (skip(1, 2)?, 0),
        M::FixExt4 => (skip(1, 4)?, 0),
        M::FixExt8 => (skip(1, 8)?, 0),
        M::FixExt16 => (skip(1, 16)?, 0),
        M::Ext8 => (skip(2, length(bytes, p, 1)?)?, 0),
        M::Ext16 => (skip(3, length(bytes, p, 2)?)?, 0),
        M::Ext32 => (skip(5, length(bytes, p, 4)?)?, 0),
        M::FixArray(n) => (p, usize::from(n)),
        M::Array16 => (skip(2, 0)?, length(bytes, p, 2)?),
        M::Array32 => (skip(4, 0)?, length(bytes, p, 4)?),
        M::FixMap(n) => (p, 2 * usize::from(n)),
        M::Map16 => (skip(2, 0)?, 2 * length(bytes, p, 2)?),
        M::Map32 => (skip(4, 0)?, 2 * length(bytes, p, 4)?),
        M::Reserved => {
            return Err(ArrayError(
                "malformed msgpack: reserved marker byte 0xc1".into(),
            ))
        }
    };
    if items > 0 {
        let depth = depth.checked_sub(1).ok_or_else(|| {
            ArrayError(format!(
                "message: arrays and maps nested deeper than {MAX_DEPTH} levels"
            ))
        })?;
        // Each element is at least one byte: a declared length the rest of
        // the message cannot hold is refused before walking it.
        if items > bytes.len() - next {
            return Err(truncated());
        }
        for _ in 0..items {
            next = scan(bytes, next, depth, budget)?;
        }
    }
    Ok(next)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodes_exactly_as_the_reference() {
        // {"actions": float32 [[0, 1]]} from openpi-protocol.md.
        let v = Value::Map(vec![(
            Value::from("actions"),
            encode_f32(&[1, 2], &[0.0, 1.0]),
        )]);
        let b = to_bytes(&v);
        let want_prefix: Vec<u8> = [
            &[0x81, 0xa7][..],
            b"actions",
            &[0x84, 0xc4, 0x0b],
            b"__ndarray__",
            &[0xc3, 0xc4, 0x04],
            b"data",
            &[0xc4, 0x08, 0, 0, 0, 0, 0, 0, 0x80, 0x3f, 0xc4, 0x05],
            b"dtype",
            &[0xa3],
            b"<f4",
            &[0xc4, 0x05],
            b"shape",
            &[0x92, 0x01, 0x02],
        ]
        .concat();
        assert_eq!(b, want_prefix);
        let back = from_bytes(&b).unwrap();
        let arr = decode("actions", &as_map(&back).unwrap()[0].1).unwrap();
        assert_eq!(arr.shape, vec![1, 2]);
        assert_eq!(arr.to_f32("actions").unwrap(), vec![0.0, 1.0]);
    }

    #[test]
    fn rejects_bad_arrays_with_the_field_name() {
        let mut m = match encode_f32(&[2], &[1.0, 2.0]) {
            Value::Map(m) => m,
            _ => unreachable!(),
        };
        m[3].1 = Value::Array(vec![Value::from(3u64)]);
        let e = decode("observation/state", &Value::Map(m.clone()).as_ref()).unwrap_err();
        assert!(
            e.0.contains("observation/state") && e.0.contains("do not fill"),
            "{}",
            e.0
        );
        m[2].1 = Value::from("|O");
        assert!(decode("x", &Value::Map(m).as_ref())
            .unwrap_err()
            .0
            .contains("not supported"));
        assert!(
            from_bytes(&[0x92, 0x01])
                .unwrap_err()
                .0
                .contains("malformed msgpack"),
            "truncated array"
        );
        assert!(from_bytes(&[0x90, 0x90])
            .unwrap_err()
            .0
            .contains("trailing"));
        let u8s = NdArray {
            shape: vec![2],
            dtype: "<f4".into(),
            data: vec![0; 8],
        };
        assert!(u8s.into_u8("img").unwrap_err().0.contains("uint8"));
    }

    #[test]
    fn a_non_ascii_dtype_is_an_error_not_a_panic() {
        // fuzz/regressions/msgpack_numpy/crash-5e5f…: dtype "đ2" made the
        // kind/size split land inside a character.
        let v = Value::Map(vec![
            (bin_key("__ndarray__"), Value::Boolean(true)),
            (bin_key("data"), Value::Binary(vec![0; 12])),
            (bin_key("dtype"), Value::from("\u{111}2")),
            (
                bin_key("shape"),
                Value::Array(vec![Value::from(2u64), Value::from(3u64)]),
            ),
        ]);
        let e = decode("state", &v.as_ref()).unwrap_err();
        assert!(e.0.contains("not a numeric numpy dtype"), "{e}");
    }

    #[test]
    fn value_counts_depth_and_declared_lengths_are_bounded_before_decoding() {
        // An array of MAX_VALUES fixints: one value too many with the array.
        let mut many = vec![0xdd];
        many.extend((MAX_VALUES as u32).to_be_bytes());
        many.extend(std::iter::repeat_n(0x01, MAX_VALUES));
        let e = from_bytes(&many).unwrap_err();
        assert!(e.0.contains("more than 65536 msgpack values"), "{e}");
        // One fewer fits.
        let mut fits = vec![0xdd];
        fits.extend((MAX_VALUES as u32 - 1).to_be_bytes());
        fits.extend(std::iter::repeat_n(0x01, MAX_VALUES - 1));
        assert!(from_bytes(&fits).is_ok());
        // Nesting.
        let deep = vec![0x91; MAX_DEPTH + 1]
            .into_iter()
            .chain([0xc0])
            .collect::<Vec<_>>();
        assert!(from_bytes(&deep).unwrap_err().0.contains("nested deeper"));
        let ok = vec![0x91; MAX_DEPTH]
            .into_iter()
            .chain([0xc0])
            .collect::<Vec<_>>();
        assert!(from_bytes(&ok).is_ok());
        // A map that declares 2^32-1 entries in five bytes, a bin that
        // declares 4 GiB: refused as truncated, nothing allocated.
        for b in [
            &[0xdf, 0xff, 0xff, 0xff, 0xff][..],
            &[0xc6, 0xff, 0xff, 0xff, 0xff, 0x00],
        ] {
            assert!(
                from_bytes(b).unwrap_err().0.contains("ends inside"),
                "{b:?}"
            );
        }
        assert!(from_bytes(&[0xc1]).unwrap_err().0.contains("reserved"));
        // Every kind of value walks to the same end as rmpv reads it.
        let v = Value::Map(vec![
            (Value::from("s"), Value::from("text")),
            (Value::from("b"), Value::Binary(vec![1; 300])),
            (
                Value::from("i"),
                Value::Array(vec![
                    Value::from(-3i64),
                    Value::from(70_000u64),
                    Value::from(1u64 << 40),
                ]),
            ),
            (
                Value::from("f"),
                Value::Array(vec![Value::F32(1.5), Value::F64(2.5)]),
            ),
            (Value::from("e"), Value::Ext(5, vec![0; 3])),
            (Value::from("n"), Value::Nil),
        ]);
        let bytes = to_bytes(&v);
        assert_eq!(from_bytes(&bytes).unwrap().to_owned(), v);
    }
}
