//! The gRPC observation (`adawam.v1.Observation`), as tonic decodes it.

use adawam_proto::v1 as pb;

use crate::error::{invalid, WireError};
use crate::observation::{WireImage, WireImageData, WireObservation, WirePrefix};

/// Converts a protobuf observation; a missing one is an error naming the
/// field. `step` is the request's exactly-once step, if it set one.
pub fn observation_from_pb(
    o: Option<pb::Observation>,
    step: Option<u64>,
) -> Result<WireObservation, WireError> {
    let o = o.ok_or_else(|| invalid("observation: required"))?;
    let mut images = Vec::with_capacity(o.images.len());
    for (i, img) in o.images.into_iter().enumerate() {
        let data = match img.data {
            Some(pb::image::Data::Encoded(b)) => WireImageData::Encoded(b),
            Some(pb::image::Data::Raw(r)) => WireImageData::Raw {
                height: r.height as usize,
                width: r.width as usize,
                channels: r.channels as usize,
                data: r.data,
            },
            None => {
                return Err(invalid(format!(
                    "observation.images[{i}] (`{}`): set `encoded` or `raw`",
                    img.camera
                )))
            }
        };
        images.push(WireImage {
            camera: img.camera,
            data,
        });
    }
    Ok(WireObservation {
        images,
        state: o.state,
        client_timestamp: o.client_timestamp,
        step,
        prefix: WirePrefix::from_fields(
            (!o.prefix_actions.is_empty()).then_some((o.prefix_actions, None)),
            o.inference_delay.map(i64::from),
        )?,
    })
}
