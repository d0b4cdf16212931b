//! A client of `flashvla serve` (the openpi protocol): connects to `ws://HOST:PORT` when given one,
//! otherwise starts a server on the demo policy in this process first, then sends LIBERO-style
//! observations and prints the chunks.
//!
//! `cargo run --example serve_client [-- ws://127.0.0.1:8000]`

use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::serve::client::{example_observation, PolicyClient};
use flashvla::serve::keys::KeyMap;
use flashvla::serve::{msgpack, ServeOptions, Server};
use flashvla::Backend;

fn main() -> flashvla::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let url = match std::env::args().nth(1) {
            Some(url) => url,
            None => {
                let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
                let worker = PolicyWorker::spawn(WorkerOptions::new(
                    PolicySource::Dir(demo.into()),
                    Backend::Gpu,
                ))?;
                let server = Server::bind("127.0.0.1:0", worker, ServeOptions::default()).await?;
                let url = format!("ws://{}", server.local_addr()?);
                tokio::spawn(server.run());
                url
            }
        };
        let mut client = PolicyClient::connect(&url).await?;
        println!("connected to {url}: {}", client.metadata);
        let state: Vec<f32> = (0..8).map(|i| 0.1 * i as f32).collect();
        for _ in 0..5 {
            let obs = example_observation(&KeyMap::libero(), &state, "put the bowl on the plate");
            let reply = client.infer(&obs).await?;
            let map = reply.as_map().cloned().unwrap_or_default();
            let hold = msgpack::get(&map, "hold").and_then(|v| v.as_bool());
            let shape = msgpack::get(&map, "actions")
                .and_then(|a| msgpack::NdArray::from_value(a, "actions"))
                .and_then(|a| a.ok())
                .map(|a| a.shape.clone());
            println!("actions {shape:?}, cold-start hold: {hold:?}");
        }
        client.close().await;
        Ok(())
    })
}
