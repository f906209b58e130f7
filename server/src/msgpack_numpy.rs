//! msgpack-numpy, the array encoding of the openpi ecosystem
//! (`shared/reference/openpi-protocol.md`): an ndarray is a msgpack map whose
//! keys are msgpack `bin` — `__ndarray__: true`, `data: <C-order bytes>`,
//! `dtype: "<f4" | "|u1" | …`, `shape: [ints]` — and a numpy scalar is
//! `{__npgeneric__: true, data, dtype}`. The decoder also accepts `str` keys.

use rmpv::Value;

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

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b.as_slice() == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// Looks `name` up in a msgpack map with `bin` or `str` keys.
pub fn get<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

/// Whether `v` is an ndarray map.
pub fn is_ndarray(v: &Value) -> bool {
    match v {
        Value::Map(m) => get(m, "__ndarray__").is_some(),
        _ => false,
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
pub fn decode(field: &str, v: &Value) -> Result<NdArray, ArrayError> {
    let m = match v {
        Value::Map(m) if get(m, "__ndarray__").is_some() => m,
        _ => {
            return Err(ArrayError(format!(
                "{field}: expected a numpy array (msgpack-numpy map)"
            )))
        }
    };
    let data = match get(m, "data") {
        Some(Value::Binary(b)) => b.clone(),
        _ => return Err(ArrayError(format!("{field}: array `data` must be bytes"))),
    };
    let dtype = match get(m, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or("").to_string(),
        _ => {
            return Err(ArrayError(format!(
                "{field}: array `dtype` must be a string"
            )))
        }
    };
    let shape = match get(m, "shape") {
        Some(Value::Array(a)) => a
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
    Ok(NdArray { shape, dtype, data })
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
pub fn numbers(field: &str, v: &Value) -> Result<Vec<f32>, ArrayError> {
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
    let one = |i: Option<usize>, x: &Value| match x {
        Value::F32(f) => Ok(*f),
        Value::F64(f) => Ok(*f as f32),
        Value::Integer(n) => n
            .as_f64()
            .map(|f| f as f32)
            .ok_or_else(|| ArrayError(format!("{field}: integer out of range"))),
        _ => Err(ArrayError(match i {
            Some(i) => format!("{field}[{i}]: expected a number"),
            None => format!("{field}: expected a numpy array or a list of numbers"),
        })),
    };
    match v {
        Value::Array(items) => items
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

/// Encodes a float32 C-order array as an ndarray map with `bin` keys.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(data)),
        (bin_key("dtype"), Value::from("<f4")),
        (
            bin_key("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// msgpack bytes of a value.
pub fn to_bytes(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// Parses msgpack bytes; trailing bytes are an error.
pub fn from_bytes(bytes: &[u8]) -> Result<Value, ArrayError> {
    let mut cursor = std::io::Cursor::new(bytes);
    let v = rmpv::decode::read_value(&mut cursor)
        .map_err(|e| ArrayError(format!("malformed msgpack: {e}")))?;
    if (cursor.position() as usize) != bytes.len() {
        return Err(ArrayError(
            "malformed msgpack: trailing bytes after the message".into(),
        ));
    }
    Ok(v)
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
        let arr = decode("actions", &back.as_map().unwrap()[0].1).unwrap();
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
        let e = decode("observation/state", &Value::Map(m.clone())).unwrap_err();
        assert!(
            e.0.contains("observation/state") && e.0.contains("do not fill"),
            "{}",
            e.0
        );
        m[2].1 = Value::from("|O");
        assert!(decode("x", &Value::Map(m))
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
        let e = decode("state", &v).unwrap_err();
        assert!(e.0.contains("not a numeric numpy dtype"), "{e}");
    }
}
