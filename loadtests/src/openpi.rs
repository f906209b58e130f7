//! A minimal openpi WebSocket client (the protocol of
//! `shared/reference/openpi-protocol.md`): the server's metadata frame, then
//! one msgpack-numpy observation per reply. Observations use the LIBERO keys
//! (`observation/image`, `observation/wrist_image`, `observation/state`,
//! `prompt`), the server's default preset.

use adawam_client::{Image, Observation};
use anyhow::{anyhow, bail, Context};
use futures::{SinkExt, StreamExt};
use rmpv::Value;
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// One connection, which is one session on the server.
pub struct Conn {
    ws: Ws,
    prompt: String,
}

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// A numpy array in msgpack-numpy's form.
fn ndarray(data: Vec<u8>, dtype: &str, shape: &[usize]) -> Value {
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from(dtype)),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// The LIBERO-keyed msgpack observation (raw images only).
pub fn encode(obs: &Observation, prompt: &str) -> anyhow::Result<Vec<u8>> {
    let keys = ["observation/image", "observation/wrist_image"];
    let mut map = Vec::new();
    for ((_, img), key) in obs.images.iter().zip(keys) {
        let Image::Raw {
            height,
            width,
            channels,
            data,
        } = img
        else {
            bail!("the openpi target sends raw images (use --encoding raw)");
        };
        map.push((
            Value::from(key),
            ndarray(data.clone(), "|u1", &[*height, *width, *channels]),
        ));
    }
    let state: Vec<u8> = obs.state.iter().flat_map(|v| v.to_le_bytes()).collect();
    map.push((
        Value::from("observation/state"),
        ndarray(state, "<f4", &[obs.state.len()]),
    ));
    map.push((Value::from("prompt"), Value::from(prompt)));
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &Value::Map(map))?;
    Ok(out)
}

fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find_map(|(k, v)| {
        let name = match k {
            Value::String(s) => s.as_str().map(str::as_bytes),
            Value::Binary(b) => Some(b.as_slice()),
            _ => None,
        };
        (name == Some(key.as_bytes())).then_some(v)
    })
}

/// Checks a reply and returns the number of actions it holds.
pub fn decode_actions(bytes: &[u8]) -> anyhow::Result<usize> {
    let v = rmpv::decode::read_value(&mut &bytes[..]).context("reply is not msgpack")?;
    let actions = get(&v, "actions").ok_or_else(|| anyhow!("reply has no `actions`"))?;
    let shape = get(actions, "shape")
        .and_then(Value::as_array)
        .ok_or_else(|| anyhow!("`actions` is not an ndarray"))?;
    Ok(shape.first().and_then(Value::as_u64).unwrap_or(0) as usize)
}

impl Conn {
    /// Connects and reads the metadata frame.
    pub async fn connect(url: &str, prompt: &str) -> anyhow::Result<Conn> {
        let (mut ws, _) = tokio_tungstenite::connect_async(url)
            .await
            .with_context(|| format!("connecting to {url}"))?;
        match ws.next().await {
            Some(Ok(Message::Binary(_))) => {}
            other => bail!("expected the metadata frame, got {other:?}"),
        }
        Ok(Conn {
            ws,
            prompt: prompt.to_string(),
        })
    }

    /// One step; errors carry the server's text frame.
    pub async fn step(&mut self, obs: &Observation) -> Result<usize, String> {
        let frame = encode(obs, &self.prompt).map_err(|e| format!("CLIENT: {e}"))?;
        self.ws
            .send(Message::Binary(frame.into()))
            .await
            .map_err(|e| format!("UNAVAILABLE: {e}"))?;
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => {
                    return decode_actions(&b).map_err(|e| format!("PROTOCOL: {e}"))
                }
                Some(Ok(Message::Text(t))) => return Err(format!("SERVER_ERROR: {t}")),
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                Some(Ok(other)) => return Err(format!("PROTOCOL: unexpected {other:?}")),
                Some(Err(e)) => return Err(format!("UNAVAILABLE: {e}")),
                None => return Err("UNAVAILABLE: connection closed".into()),
            }
        }
    }

    /// Closes the connection (the server frees the session).
    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_use_bin_keys_and_replies_decode() {
        let obs = Observation {
            images: vec![
                (
                    "front".into(),
                    Image::Raw {
                        height: 1,
                        width: 1,
                        channels: 3,
                        data: vec![1, 2, 3],
                    },
                ),
                (
                    "wrist".into(),
                    Image::Raw {
                        height: 1,
                        width: 1,
                        channels: 3,
                        data: vec![4, 5, 6],
                    },
                ),
            ],
            state: vec![0.0, 1.0],
            client_timestamp: None,
            prefix: None,
        };
        let bytes = encode(&obs, "do it").unwrap();
        let v = rmpv::decode::read_value(&mut &bytes[..]).unwrap();
        let img = get(&v, "observation/image").unwrap();
        assert!(matches!(&img.as_map().unwrap()[0].0, Value::Binary(k) if k == b"__ndarray__"));
        let reply = Value::Map(vec![(
            Value::from("actions"),
            ndarray(vec![0; 16 * 7 * 4], "<f4", &[16, 7]),
        )]);
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &reply).unwrap();
        assert_eq!(decode_actions(&out).unwrap(), 16);
        assert!(decode_actions(b"\x90").is_err());
    }
}
