//! The live view: the same channels a recording holds, served while they happen through the
//! Foxglove SDK's WebSocket server, for the Foxglove app ("Open connection", Foxglove
//! WebSocket, `ws://HOST:PORT`).

use crate::format;
use crate::RecordError;
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use std::collections::HashMap;
use std::sync::Arc;

/// A WebSocket server and the channels advertised on it so far.
pub struct LiveView {
    ctx: Arc<Context>,
    server: foxglove::WebSocketServerHandle,
    channels: HashMap<String, Arc<RawChannel>>,
}

impl LiveView {
    /// Serves on `host:port` (0: any free port; see [`LiveView::port`]).
    pub async fn start(host: &str, port: u16) -> Result<Self, RecordError> {
        let ctx = Context::new();
        let server = WebSocketServer::new()
            .name("equibridge")
            .context(&ctx)
            .bind(host, port)
            .start()
            .await
            .map_err(|e| RecordError::Live(format!("{host}:{port}: {e}")))?;
        Ok(LiveView {
            ctx,
            server,
            channels: HashMap::new(),
        })
    }

    pub fn port(&self) -> u16 {
        self.server.port()
    }

    /// Sends one JSON message on `topic` (advertised with `schema` the first time).
    pub fn put(&mut self, topic: &str, schema: &str, log_ns: u64, json: &[u8]) {
        let ch = match self.channels.get(topic) {
            Some(c) => c.clone(),
            None => {
                let built = ChannelBuilder::new(topic)
                    .context(&self.ctx)
                    .message_encoding("json")
                    .schema(Schema::new(
                        schema,
                        "jsonschema",
                        format::schema_json(schema).into_bytes(),
                    ))
                    .build_raw();
                match built {
                    Ok(c) => {
                        self.channels.insert(topic.to_string(), c.clone());
                        c
                    }
                    Err(e) => {
                        tracing::warn!(topic, "live view: cannot advertise the channel: {e}");
                        return;
                    }
                }
            }
        };
        ch.log_with_meta(
            json,
            PartialMetadata {
                log_time: Some(log_ns),
            },
        );
    }

    /// Stops the server (clients see the connection close).
    pub fn stop(self) {
        let _ = self.server.stop();
    }
}
