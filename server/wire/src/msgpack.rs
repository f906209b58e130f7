//! The HTTP API's msgpack act body: `images` (camera to PNG/JPEG bytes or
//! a uint8 msgpack-numpy array), `state` (numbers), and the optional
//! `client_timestamp` and `step`.

use rmpv::ValueRef;

use crate::error::{invalid, WireError};
use crate::json::raw_image;
use crate::msgpack_numpy as mpn;
use crate::observation::{WireImage, WireImageData, WireObservation, WirePrefix};

const FIELDS: [&str; 6] = [
    "images",
    "state",
    "client_timestamp",
    "step",
    "prefix_actions",
    "inference_delay",
];

/// Decodes a msgpack act body (untrusted input: fuzzed by `fuzz/`).
pub fn act_from_msgpack(bytes: &[u8]) -> Result<WireObservation, WireError> {
    let v = mpn::from_bytes(bytes).map_err(|e| invalid(e.0))?;
    let map = mpn::as_map(&v).ok_or_else(|| invalid("body: expected a msgpack map"))?;
    for (k, _) in map {
        let name = mpn::text(k).unwrap_or("");
        if !FIELDS.contains(&name) {
            return Err(invalid(format!("body: unknown field `{name}`")));
        }
    }
    let images_v = mpn::get(map, "images").ok_or_else(|| invalid("images: missing field"))?;
    let images_m = mpn::as_map(images_v)
        .ok_or_else(|| invalid("images: expected a map of camera to image"))?;
    let mut images = Vec::with_capacity(images_m.len());
    for (k, img) in images_m {
        let camera = mpn::text(k)
            .ok_or_else(|| invalid("images: camera names must be strings"))?
            .to_string();
        let field = format!("images.{camera}");
        let data = match img {
            ValueRef::Binary(b) => WireImageData::Encoded(b.to_vec()),
            v if mpn::is_ndarray(v) => {
                let a = mpn::decode(&field, v).map_err(|e| invalid(e.0))?;
                let shape = a.shape.clone();
                raw_image(&field, &shape, a.into_u8(&field).map_err(|e| invalid(e.0))?)?
            }
            other => {
                return Err(invalid(format!(
                    "{field}: expected PNG/JPEG bytes or a uint8 numpy array, got {}",
                    mpn::kind(other)
                )))
            }
        };
        images.push(WireImage { camera, data });
    }
    let state = mpn::numbers(
        "state",
        mpn::get(map, "state").ok_or_else(|| invalid("state: missing field"))?,
    )
    .map_err(|e| invalid(e.0))?;
    let client_timestamp = match mpn::get(map, "client_timestamp") {
        None | Some(ValueRef::Nil) => None,
        Some(v) => {
            Some(mpn::as_f64(v).ok_or_else(|| invalid("client_timestamp: expected a number"))?)
        }
    };
    let step = match mpn::get(map, "step") {
        None | Some(ValueRef::Nil) => None,
        Some(v) => Some(v.as_u64().ok_or_else(|| {
            invalid(format!(
                "step: expected a non-negative integer, got {}",
                mpn::kind(v)
            ))
        })?),
    };
    Ok(WireObservation {
        images,
        state,
        client_timestamp,
        step,
        prefix: prefix(map)?,
    })
}

/// The real-time chunking keys of a msgpack map (the HTTP body, an openpi
/// frame): `prefix_actions` (a 2-D float array or a list of rows) and
/// `inference_delay` (an integer).
pub fn prefix(map: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<Option<WirePrefix>, WireError> {
    let actions = match mpn::get(map, "prefix_actions") {
        None | Some(ValueRef::Nil) => None,
        Some(v) => {
            let (values, width) = mpn::matrix("prefix_actions", v).map_err(|e| invalid(e.0))?;
            Some((values, Some(width)))
        }
    };
    let delay = match mpn::get(map, "inference_delay") {
        None | Some(ValueRef::Nil) => None,
        Some(v) => Some(integer(v).ok_or_else(|| {
            invalid(format!(
                "inference_delay: expected an integer, got {}",
                mpn::kind(v)
            ))
        })?),
    };
    WirePrefix::from_fields(actions, delay)
}

fn integer(v: &ValueRef<'_>) -> Option<i64> {
    match v {
        ValueRef::Integer(n) => n.as_i64(),
        _ => None,
    }
}
