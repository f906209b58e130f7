//! The HTTP API's JSON act body: camera images (base64 PNG/JPEG, or raw
//! uint8 HWC pixels as a list or base64) and the proprio state.
//!
//! The image forms are told apart by hand-written visitors, not by serde's
//! untagged enums: an untagged enum buffers each value into serde's
//! generic `Content` tree before trying the variants (16–32 bytes a
//! number), and its one error says only that no variant matched. Here a
//! list of pixels goes straight into a `Vec<u8>`, and every mistake names
//! its field: `images.front.data[3]: 300 is not a pixel value (0-255)`.

use std::collections::BTreeMap;
use std::fmt;

use base64::engine::general_purpose::STANDARD as B64;
use base64::Engine;
use serde::de::{self, DeserializeOwned, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::{invalid, WireError};
use crate::observation::{WireImage, WireImageData, WireObservation, WirePrefix};

/// A camera image in JSON: a base64 PNG/JPEG string, `{"encoded": base64}`,
/// or raw uint8 HWC pixels `{"shape": [h, w, c], "data": [..] | base64}`.
#[derive(Debug, Serialize, ToSchema, PartialEq)]
#[serde(untagged)]
pub enum JsonImage {
    /// Base64 of a PNG or JPEG file.
    Base64(String),
    /// Base64 of a PNG or JPEG file.
    Encoded {
        /// The file, base64.
        encoded: String,
    },
    /// Raw pixels.
    Raw {
        /// `[height, width, channels]`.
        shape: Vec<usize>,
        /// Bytes, as a list of 0-255 or a base64 string.
        data: RawData,
    },
}

/// Raw pixel bytes in JSON.
#[derive(Debug, Serialize, ToSchema, PartialEq)]
#[serde(untagged)]
pub enum RawData {
    /// A list of 0-255 values.
    List(Vec<u8>),
    /// Base64 of the bytes.
    Base64(String),
}

/// `POST /v1/sessions/{id}/act` body (JSON form).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    /// Camera name to image.
    pub images: BTreeMap<String, JsonImage>,
    /// Proprio state.
    pub state: Vec<f32>,
    /// Echoed back.
    #[serde(default)]
    pub client_timestamp: Option<f64>,
    /// The episode step this request is for (exactly-once retries): the
    /// session's `step` before it. A retry of the step just applied gets
    /// the same reply again; any other step is a 409.
    #[serde(default)]
    pub step: Option<u64>,
    /// Real-time chunking: the actions the robot will still execute from
    /// its previous chunk when this observation was taken, as rows of
    /// `action_dim` values in robot units (1 to `chunk_len` rows).
    #[serde(default)]
    pub prefix_actions: Option<Vec<Vec<f32>>>,
    /// Real-time chunking: control steps until this chunk arrives (the
    /// first `inference_delay` actions follow the prefix); 0 when absent.
    #[serde(default)]
    pub inference_delay: Option<i64>,
}

const IMAGE_FORMS: &str =
    "a base64 PNG/JPEG string, {\"encoded\": base64}, or {\"shape\": [h, w, c], \"data\": [0-255, ...] | base64}";

impl<'de> Deserialize<'de> for JsonImage {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = JsonImage;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(IMAGE_FORMS)
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<JsonImage, E> {
                Ok(JsonImage::Base64(s.to_string()))
            }
            fn visit_string<E: de::Error>(self, s: String) -> Result<JsonImage, E> {
                Ok(JsonImage::Base64(s))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<JsonImage, A::Error> {
                let (mut encoded, mut shape, mut data) = (None, None, None);
                while let Some(key) = map.next_key::<String>()? {
                    match key.as_str() {
                        "encoded" if encoded.is_none() => {
                            encoded = Some(map.next_value::<String>()?)
                        }
                        "shape" if shape.is_none() => shape = Some(map.next_value::<Shape>()?.0),
                        "data" if data.is_none() => data = Some(map.next_value::<RawData>()?),
                        "encoded" | "shape" | "data" => {
                            return Err(de::Error::custom(format!("`{key}` given twice")))
                        }
                        other => {
                            return Err(de::Error::custom(format!(
                                "unknown field `{other}`; expected `encoded`, or `shape` and `data`"
                            )))
                        }
                    }
                }
                match (encoded, shape, data) {
                    (Some(encoded), None, None) => Ok(JsonImage::Encoded { encoded }),
                    (None, Some(shape), Some(data)) => Ok(JsonImage::Raw { shape, data }),
                    (Some(_), _, _) => Err(de::Error::custom(
                        "`encoded` cannot be combined with `shape` or `data`",
                    )),
                    (None, Some(_), None) => Err(de::Error::custom("raw image: `data` is missing")),
                    (None, None, Some(_)) => {
                        Err(de::Error::custom("raw image: `shape` is missing"))
                    }
                    (None, None, None) => Err(de::Error::custom(format!(
                        "an empty object is not an image; expected {IMAGE_FORMS}"
                    ))),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// `[height, width, channels]` with non-negative integers.
struct Shape(Vec<usize>);

impl<'de> Deserialize<'de> for Shape {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Shape;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("[height, width, channels] as non-negative integers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Shape, A::Error> {
                let mut dims = Vec::new();
                while let Some(d) = seq.next_element::<Dim>()? {
                    if dims.len() == 8 {
                        return Err(de::Error::custom(
                            "more than 8 dimensions; expected [height, width, channels]",
                        ));
                    }
                    dims.push(d.0);
                }
                Ok(Shape(dims))
            }
        }
        d.deserialize_seq(V)
    }
}

/// One image dimension.
struct Dim(usize);

impl<'de> Deserialize<'de> for Dim {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Dim;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a non-negative integer")
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Dim, E> {
                usize::try_from(v)
                    .map(Dim)
                    .map_err(|_| E::custom(format!("{v} is too large for a dimension")))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Dim, E> {
                u64::try_from(v)
                    .map_err(|_| E::custom(format!("{v} is negative; a dimension is at least 0")))
                    .and_then(|v| self.visit_u64(v))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Dim, E> {
                Err(E::custom(format!("{v} is not an integer")))
            }
        }
        d.deserialize_any(V)
    }
}

impl<'de> Deserialize<'de> for RawData {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawData;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a list of pixel values 0-255 or a base64 string")
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<RawData, E> {
                Ok(RawData::Base64(s.to_string()))
            }
            fn visit_string<E: de::Error>(self, s: String) -> Result<RawData, E> {
                Ok(RawData::Base64(s))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<RawData, A::Error> {
                // No size hint from JSON; the list grows as it is read and
                // holds one byte per pixel value.
                let mut out = Vec::new();
                while let Some(p) = seq.next_element::<Pixel>()? {
                    out.push(p.0);
                }
                Ok(RawData::List(out))
            }
        }
        d.deserialize_any(V)
    }
}

/// One pixel value.
struct Pixel(u8);

impl<'de> Deserialize<'de> for Pixel {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Pixel;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a pixel value 0-255")
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Pixel, E> {
                u8::try_from(v)
                    .map(Pixel)
                    .map_err(|_| E::custom(format!("{v} is not a pixel value (0-255)")))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Pixel, E> {
                Err(E::custom(format!("{v} is not a pixel value (0-255)")))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Pixel, E> {
                Err(E::custom(format!(
                    "{v} is not a pixel value (0-255 integers; raw images are uint8)"
                )))
            }
        }
        d.deserialize_any(V)
    }
}

/// Parses a JSON body; an error names the field's path
/// (`images.front.data[3]: …`), or says the body is malformed.
pub fn parse<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let syntax = matches!(
            e.inner().classify(),
            serde_json::error::Category::Syntax | serde_json::error::Category::Eof
        );
        if syntax || path == "." {
            invalid(format!("malformed JSON body: {}", e.inner()))
        } else {
            invalid(format!("{path}: {}", e.inner()))
        }
    })
}

/// Base64 of `field`, decoded.
pub fn decode_b64(field: &str, s: &str) -> Result<Vec<u8>, WireError> {
    B64.decode(s.as_bytes())
        .map_err(|e| invalid(format!("{field}: not valid base64: {e}")))
}

/// A raw image of `shape` `[h, w, c]` with `data`.
pub fn raw_image(field: &str, shape: &[usize], data: Vec<u8>) -> Result<WireImageData, WireError> {
    match shape {
        [h, w, c] => Ok(WireImageData::Raw {
            height: *h,
            width: *w,
            channels: *c,
            data,
        }),
        _ => Err(invalid(format!(
            "{field}.shape: expected [height, width, channels], got {shape:?}"
        ))),
    }
}

/// A JSON act body (untrusted input: fuzzed by `fuzz/`).
pub fn act_from_json(bytes: &[u8]) -> Result<WireObservation, WireError> {
    let body: ActBody = parse(bytes)?;
    let mut images = Vec::with_capacity(body.images.len());
    for (camera, img) in body.images {
        let field = format!("images.{camera}");
        let data = match img {
            JsonImage::Base64(s) | JsonImage::Encoded { encoded: s } => {
                WireImageData::Encoded(decode_b64(&field, &s)?)
            }
            JsonImage::Raw { shape, data } => {
                let bytes = match data {
                    RawData::List(v) => v,
                    RawData::Base64(s) => decode_b64(&format!("{field}.data"), &s)?,
                };
                raw_image(&field, &shape, bytes)?
            }
        };
        images.push(WireImage { camera, data });
    }
    Ok(WireObservation {
        images,
        state: body.state,
        client_timestamp: body.client_timestamp,
        step: body.step,
        prefix: WirePrefix::from_fields(
            body.prefix_actions
                .map(|rows| {
                    crate::msgpack_numpy::flatten_rows("prefix_actions", rows)
                        .map(|(values, width)| (values, Some(width)))
                        .map_err(|e| invalid(e.0))
                })
                .transpose()?,
            body.inference_delay,
        )?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(body: &str) -> String {
        act_from_json(body.as_bytes()).unwrap_err().to_string()
    }

    #[test]
    fn every_image_form_decodes() {
        let obs = act_from_json(
            br#"{"images": {"a": "iVBO", "b": {"encoded": "iVBO"},
                 "c": {"shape": [1, 2, 3], "data": [0, 1, 2, 3, 4, 255]},
                 "d": {"shape": [1, 1, 3], "data": "AAEC"}},
                 "state": [0.5], "step": 4}"#,
        )
        .unwrap();
        assert_eq!(obs.step, Some(4));
        assert_eq!(obs.images.len(), 4);
        assert_eq!(
            obs.images[0].data,
            WireImageData::Encoded(vec![0x89, 0x50, 0x4e])
        );
        assert_eq!(obs.images[1].data, obs.images[0].data);
        assert_eq!(
            obs.images[2].data,
            WireImageData::Raw {
                height: 1,
                width: 2,
                channels: 3,
                data: vec![0, 1, 2, 3, 4, 255]
            }
        );
        assert_eq!(
            obs.images[3].data,
            WireImageData::Raw {
                height: 1,
                width: 1,
                channels: 3,
                data: vec![0, 1, 2]
            }
        );
    }

    #[test]
    fn every_mistake_names_its_field_and_what_is_wrong() {
        let cases = [
            (
                r#"{"images": {"f": null}, "state": []}"#,
                "images.f: invalid type: null, expected a base64 PNG/JPEG string",
            ),
            (
                r#"{"images": {"f": 7}, "state": []}"#,
                "images.f: invalid type: integer `7`, expected a base64",
            ),
            (
                r#"{"images": {"f": {"shape": [1, 1, 3], "data": [0, 300, 0]}}, "state": []}"#,
                "images.f.data[1]: 300 is not a pixel value (0-255)",
            ),
            (
                r#"{"images": {"f": {"shape": [1, 1, 3], "data": [0, -1, 0]}}, "state": []}"#,
                "images.f.data[1]: -1 is not a pixel value",
            ),
            (
                r#"{"images": {"f": {"shape": [1, 1, 3], "data": [0.5]}}, "state": []}"#,
                "images.f.data[0]: 0.5 is not a pixel value",
            ),
            (
                r#"{"images": {"f": {"shape": [-1, 1, 3], "data": []}}, "state": []}"#,
                "images.f.shape[0]: -1 is negative",
            ),
            (
                r#"{"images": {"f": {"shape": [1, 1, 3]}}, "state": []}"#,
                "images.f: raw image: `data` is missing",
            ),
            (
                r#"{"images": {"f": {"data": [1]}}, "state": []}"#,
                "images.f: raw image: `shape` is missing",
            ),
            (
                r#"{"images": {"f": {}}, "state": []}"#,
                "images.f: an empty object is not an image",
            ),
            (
                r#"{"images": {"f": {"png": "x"}}, "state": []}"#,
                "images.f: unknown field `png`",
            ),
            (
                r#"{"images": {"f": {"encoded": "x", "data": [1]}}, "state": []}"#,
                "cannot be combined",
            ),
            (
                r#"{"images": {"f": {"shape": [1, 3], "data": [1, 2, 3]}}, "state": []}"#,
                "images.f.shape: expected [height, width, channels], got [1, 3]",
            ),
            (
                r#"{"images": {"f": "%%%"}, "state": []}"#,
                "images.f: not valid base64",
            ),
            (
                r#"{"images": {}, "state": [], "step": -1}"#,
                "step: invalid value: integer `-1`",
            ),
            (r#"{"images": {}"#, "malformed JSON body"),
        ];
        for (body, want) in cases {
            let e = err(body);
            assert!(
                e.starts_with(want) || e.contains(want),
                "{body}\n  got: {e}\n want: {want}"
            );
        }
    }
}
