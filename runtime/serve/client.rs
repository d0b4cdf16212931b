//! A minimal openpi-protocol client in Rust: what the tests and `flashvla bench-serve` drive the
//! server with, and what a Rust application can use to query any openpi-compatible server.

use super::msgpack;
use crate::error::{Error, Result};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

/// A connection to an openpi-protocol policy server.
pub struct PolicyClient {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
    /// The server's metadata frame.
    pub metadata: Value,
}

fn ws_error(e: impl std::fmt::Display) -> Error {
    Error::Io(std::io::Error::other(format!("websocket: {e}")))
}

impl PolicyClient {
    /// Connects to `ws://host:port` and reads the metadata frame.
    pub async fn connect(url: &str) -> Result<PolicyClient> {
        // Like openpi's client: no message-size limit.
        let mut config = WebSocketConfig::default();
        config.max_message_size = None;
        config.max_frame_size = None;
        let (mut ws, _) = tokio_tungstenite::connect_async_with_config(url, Some(config), true)
            .await
            .map_err(ws_error)?;
        let metadata = match ws.next().await {
            Some(Ok(Message::Binary(b))) => msgpack::decode(&b)?,
            other => {
                return Err(Error::Request(format!(
                    "expected the metadata frame, got {other:?}"
                )))
            }
        };
        Ok(PolicyClient { ws, metadata })
    }

    /// Sends one observation map, returns the result map. A text frame from the server (its
    /// error report) becomes `Error::Request` carrying the server's message.
    pub async fn infer(&mut self, obs: &Value) -> Result<Value> {
        self.infer_bytes(msgpack::encode(obs)).await
    }

    /// [`PolicyClient::infer`] with an already-encoded frame.
    pub async fn infer_bytes(&mut self, frame: Vec<u8>) -> Result<Value> {
        self.ws
            .send(Message::Binary(frame.into()))
            .await
            .map_err(ws_error)?;
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => return msgpack::decode(&b),
                Some(Ok(Message::Text(t))) => {
                    return Err(Error::Request(format!("server error: {}", t.as_str())))
                }
                Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                Some(Ok(Message::Close(f))) => {
                    return Err(Error::Request(format!(
                        "server closed the connection: {f:?}"
                    )))
                }
                Some(Err(e)) => return Err(ws_error(e)),
                None => return Err(ws_error("connection closed")),
            }
        }
    }

    /// The underlying websocket (tests send raw frames and pings through it).
    pub fn socket(&mut self) -> &mut WebSocketStream<MaybeTlsStream<TcpStream>> {
        &mut self.ws
    }

    /// Closes the connection.
    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }
}

/// A well-formed observation for `keys`: its images (224×224, HWC u8; ALOHA's CHW), its state keys
/// splitting `state` in order (DROID: 7 joints + 1 gripper), and `prompt`. For tests, benchmarks
/// and examples.
pub fn example_observation(keys: &super::keys::KeyMap, state: &[f32], prompt: &str) -> Value {
    let mut root: Vec<(Value, Value)> = Vec::new();
    let mut nested: Vec<(String, Vec<(Value, Value)>)> = Vec::new();
    let mut put = |key: &str, v: Value, root: &mut Vec<(Value, Value)>| match key.split_once('/') {
        // LIBERO/DROID spell the slash into flat keys; ALOHA nests under `images`.
        Some((outer, inner)) if outer == "images" => {
            match nested.iter_mut().find(|(k, _)| k == outer) {
                Some((_, m)) => m.push((Value::from(inner), v)),
                None => nested.push((outer.to_string(), vec![(Value::from(inner), v)])),
            }
        }
        _ => root.push((Value::from(key), v)),
    };
    for (i, ik) in keys.images.iter().enumerate() {
        let chw = ik.key.starts_with("images/");
        let shape: [usize; 3] = if chw { [3, 224, 224] } else { [224, 224, 3] };
        let data: Vec<u8> = (0..224 * 224 * 3)
            .map(|p| ((p * 31 + i * 17) % 251) as u8)
            .collect();
        put(&ik.key, msgpack::ndarray_u8(&shape, &data), &mut root);
    }
    // DROID's gripper is the last value; every other key set has one state key.
    let split = if keys.state.len() == 2 {
        vec![state.len().saturating_sub(1), state.len()]
    } else {
        vec![state.len()]
    };
    let mut start = 0;
    for (k, &end) in keys.state.iter().zip(&split) {
        let part = &state[start.min(end)..end];
        put(k, msgpack::ndarray_f32(&[part.len()], part), &mut root);
        start = end;
    }
    for (k, m) in nested {
        root.push((Value::from(k.as_str()), Value::Map(m)));
    }
    root.push((Value::from(keys.prompt.as_str()), Value::from(prompt)));
    Value::Map(root)
}
