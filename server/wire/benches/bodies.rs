//! Request bodies of about 16 MiB (the default `--max-body-bytes`), each
//! the worst of its kind for a decoder's memory: shared by the bound test
//! (`tests/decode_memory.rs`) and the benchmark (`benches/decode_memory.rs`).

use adawam_wire::msgpack_numpy as mpn;
use adawam_wire::openpi::{self, KeyMap};
use adawam_wire::{json, msgpack, WireError, WireObservation};
use base64::Engine;
use rmpv::Value;

/// The default body limit.
pub const SIZE: usize = 16 << 20;

/// A decoder under test.
pub type Decode = fn(&[u8]) -> Result<WireObservation, WireError>;

fn openpi_libero(b: &[u8]) -> Result<WireObservation, WireError> {
    let cams = ["front".to_string(), "wrist".to_string()];
    let keys = KeyMap::preset("libero", 2).map_err(WireError::Invalid)?;
    openpi::parse(b)?.observation(&keys, &cams)
}

fn pixels_json(n: usize) -> String {
    let mut s = String::with_capacity(n * 4);
    for i in 0..n {
        s.push_str(if i % 2 == 0 { "255," } else { "17," });
    }
    s.pop();
    s
}

/// One case: its name, how to build the body, the decoder, and whether
/// the decoder accepts it.
pub struct Case {
    /// What the body is.
    pub name: &'static str,
    /// Builds it.
    pub build: fn() -> Vec<u8>,
    /// The decoder it goes to.
    pub decode: Decode,
    /// Whether that decoder accepts it.
    pub accepted: bool,
}

fn list_body() -> Vec<u8> {
    // JSON: raw pixels as a list of numbers (3.5 bytes a pixel).
    let n = SIZE * 2 / 7;
    let side = ((n / 3) as f64).sqrt() as usize;
    format!(
        r#"{{"images": {{"front": {{"shape": [{side}, {side}, 3], "data": [{}]}}}}, "state": [0.0]}}"#,
        pixels_json(side * side * 3)
    )
    .into_bytes()
}

fn b64_body() -> Vec<u8> {
    // JSON: one base64 PNG string of 16 MiB.
    let b64 = base64::engine::general_purpose::STANDARD;
    format!(
        r#"{{"images": {{"front": "{}"}}, "state": [0.0]}}"#,
        b64.encode(vec![7u8; SIZE / 4 * 3])
    )
    .into_bytes()
}

fn state_body() -> Vec<u8> {
    // JSON: a state of 4M numbers.
    format!(
        r#"{{"images": {{}}, "state": [{}]}}"#,
        pixels_json(SIZE / 4)
    )
    .into_bytes()
}

fn ndarray_body() -> Vec<u8> {
    // msgpack: a 16 MiB uint8 ndarray image.
    let side = ((SIZE / 3) as f64).sqrt() as usize;
    mpn::to_bytes(&Value::Map(vec![
        (
            Value::from("images"),
            Value::Map(vec![(
                Value::from("front"),
                mpn::encode_u8(&[side, side, 3], vec![9; side * side * 3]),
            )]),
        ),
        (Value::from("state"), Value::Array(vec![Value::F32(0.0)])),
    ]))
}

fn ints_body() -> Vec<u8> {
    // msgpack: a state of 16M one-byte integers.
    let mut ints = vec![0x82, 0xa6];
    ints.extend(b"images");
    ints.push(0x80);
    ints.push(0xa5);
    ints.extend(b"state");
    ints.push(0xdd);
    ints.extend((SIZE as u32).to_be_bytes());
    ints.extend(std::iter::repeat_n(0x01, SIZE));
    ints
}

fn frame_body() -> Vec<u8> {
    // openpi: LIBERO's two views as 8 MiB ndarrays each.
    let side = ((SIZE / 6) as f64).sqrt() as usize;
    mpn::to_bytes(&Value::Map(vec![
        (
            Value::from("observation/image"),
            mpn::encode_u8(&[side, side, 3], vec![1; side * side * 3]),
        ),
        (
            Value::from("observation/wrist_image"),
            mpn::encode_u8(&[side, side, 3], vec![2; side * side * 3]),
        ),
        (
            Value::from("observation/state"),
            Value::Array(vec![Value::F32(0.0); 8]),
        ),
        (
            Value::from("prompt"),
            Value::from("put the bowl on the plate"),
        ),
    ]))
}

fn junk_body() -> Vec<u8> {
    // openpi: a frame of 16M one-byte integers under an unused key.
    let mut junk = vec![0x81, 0xa4];
    junk.extend(b"junk");
    junk.push(0xdd);
    junk.extend((SIZE as u32).to_be_bytes());
    junk.extend(std::iter::repeat_n(0x01, SIZE));
    junk
}

/// Every case.
pub fn cases() -> Vec<Case> {
    let case = |name, build, decode, accepted| Case {
        name,
        build,
        decode,
        accepted,
    };
    vec![
        case(
            "JSON, raw pixels as a list",
            list_body as fn() -> Vec<u8>,
            json::act_from_json as Decode,
            true,
        ),
        case("JSON, base64 image", b64_body, json::act_from_json, true),
        case(
            "JSON, state of 4M numbers",
            state_body,
            json::act_from_json,
            true,
        ),
        case(
            "msgpack, uint8 ndarray image",
            ndarray_body,
            msgpack::act_from_msgpack,
            true,
        ),
        case(
            "msgpack, state of 16M integers",
            ints_body,
            msgpack::act_from_msgpack,
            false,
        ),
        case("openpi, two ndarray views", frame_body, openpi_libero, true),
        case(
            "openpi, 16M integers under an unused key",
            junk_body,
            openpi_libero,
            false,
        ),
    ]
}
