//! The openpi-protocol server, driven in-process by a websocket client: the metadata frame,
//! lock-step results equal to a directly driven `Streamer`, `/healthz`, the key sets, error frames
//! with close code 1011 for every kind of bad request (and the server carrying on), pings during
//! inference, clients vanishing mid-request, per-connection episodes, and a 5,000-request soak.

use flashvla::control::worker::{
    Backend, InferReply, InferRequest, PolicyInfo, PolicySource, PolicyWorker, SessionId, Sessions,
    WorkerOptions,
};
use flashvla::model::Observation;
use flashvla::serve::client::{example_observation, PolicyClient};
use flashvla::serve::keys::{encode_prompt, KeyChoice, KeyMap};
use flashvla::serve::msgpack::{self, get, NdArray};
use flashvla::serve::{ServeOptions, Server, ServerStats};
use flashvla::Result;
use flashvla::{Policy, StreamOptions};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;

const DEMO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");

fn demo_worker() -> Arc<PolicyWorker> {
    PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(DEMO.into()),
        Backend::Gpu,
    ))
    .unwrap()
}

fn quiet(keys: KeyChoice) -> ServeOptions {
    ServeOptions {
        keys,
        log: false,
        ..ServeOptions::default()
    }
}

async fn start(worker: Arc<PolicyWorker>, opts: ServeOptions) -> (String, Arc<ServerStats>) {
    let server = Server::bind("127.0.0.1:0", worker, opts).await.unwrap();
    let url = format!("ws://{}", server.local_addr().unwrap());
    let stats = server.stats();
    tokio::spawn(server.run());
    (url, stats)
}

fn state8(k: usize) -> Vec<f32> {
    (0..8).map(|i| (0.2 * k as f32 + i as f32).cos()).collect()
}

fn field<'a>(v: &'a Value, key: &str) -> &'a Value {
    get(v.as_map().expect("a map"), key).unwrap_or_else(|| panic!("no `{key}` in {v}"))
}

fn actions(v: &Value) -> (Vec<usize>, Vec<f32>) {
    let a = NdArray::from_value(field(v, "actions"), "actions")
        .expect("an ndarray")
        .unwrap();
    assert_eq!(a.dtype.descr(), "<f4");
    (a.shape.clone(), a.to_f32())
}

/// What an openpi client sees after a failed request: a text frame, then close code 1011.
async fn expect_error_frame(c: &mut PolicyClient, needle: &str) {
    let text = match c.socket().next().await {
        Some(Ok(Message::Text(t))) => t.to_string(),
        other => panic!("expected an error text frame, got {other:?}"),
    };
    assert!(text.contains(needle), "error {text:?} lacks {needle:?}");
    match c.socket().next().await {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(f.code, CloseCode::Error),
        other => panic!("expected close 1011, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_match_a_direct_streamer_and_carry_openpi_fields() {
    let worker = demo_worker();
    let info = worker.info().clone();
    let (url, _) = start(worker, quiet(KeyChoice::Auto)).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    assert_eq!(field(&c.metadata, "server").as_str(), Some("flashvla"));
    assert_eq!(field(&c.metadata, "action_dim").as_u64(), Some(7));
    assert_eq!(field(&c.metadata, "mode").as_str(), Some("streaming"));

    let prompt = "put the bowl on the plate";
    let mut results = Vec::new();
    for k in 0..info.cold_inferences + 3 {
        let obs = example_observation(&KeyMap::libero(), &state8(k), prompt);
        let r = c.infer(&obs).await.unwrap();
        let (shape, _) = actions(&r);
        assert_eq!(shape, vec![info.chunk_rows, info.action_dim]);
        assert_eq!(
            field(&r, "hold").as_bool(),
            Some(k < info.cold_inferences),
            "request {k}"
        );
        assert_eq!(field(&r, "inference_index").as_u64(), Some(k as u64 + 1));
        let pt = msgpack::as_number(field(field(&r, "policy_timing"), "infer_ms")).unwrap();
        let st = field(&r, "server_timing");
        let st_ms = msgpack::as_number(field(st, "infer_ms")).unwrap();
        assert!(pt > 0.0 && st_ms >= pt, "{pt} {st_ms}");
        let prev = st.as_map().and_then(|m| get(m, "prev_total_ms"));
        assert_eq!(
            prev.is_some(),
            k > 0,
            "prev_total_ms from the second request on"
        );
        results.push(r);
    }
    c.close().await;

    // The same observations through the library directly, same seed (0, the server default).
    let gpu = std::sync::Arc::new(flashvla::Gpu::from_env().unwrap());
    let policy = Policy::load_on(&gpu, DEMO).unwrap();
    let mut s = policy.streamer(StreamOptions { seed: 0 }).unwrap();
    for (k, r) in results.iter().enumerate() {
        let obs = Observation {
            images: Vec::new(),
            tokens: encode_prompt(&info, prompt, &state8(k)).unwrap(),
            state: state8(k),
        };
        s.observe(&obs).unwrap();
        let want = s.step().unwrap();
        let (_, got) = actions(r);
        for (x, y) in got.iter().zip(want.actions().concat()) {
            assert!((x - y).abs() <= 1e-5, "request {k}: {x} vs {y}");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthz_answers_200_before_any_upgrade() {
    let (url, stats) = start(scripted(None).0, quiet(KeyChoice::Auto)).await;
    let addr = url.trim_start_matches("ws://").to_string();
    let mut tcp = tokio::net::TcpStream::connect(&addr).await.unwrap();
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    tcp.read_to_string(&mut body).await.unwrap();
    assert!(body.starts_with("HTTP/1.1 200 OK"), "{body}");
    assert!(body.ends_with("\r\n\r\nOK\n"), "{body}");
    assert_eq!(
        stats
            .health_checks
            .load(std::sync::atomic::Ordering::Relaxed),
        1
    );
    // A websocket on the same port still works.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let obs = example_observation(&KeyMap::libero(), &[0.5; 8], "x");
    c.infer(&obs).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn libero_droid_and_custom_key_sets_map_onto_the_policy() {
    let (worker, seen) = scripted(None);
    let (url, _) = start(Arc::clone(&worker), quiet(KeyChoice::Auto)).await;
    let st = state8(3);
    for keys in [KeyMap::libero(), KeyMap::droid()] {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        let r = c
            .infer(&example_observation(&keys, &st, "go"))
            .await
            .unwrap();
        assert_eq!(field(&r, "keys").as_str(), Some(keys.name.as_str()));
        let last = seen.lock().unwrap().last().cloned().unwrap();
        assert_eq!(last.state, st, "{}", keys.name);
        assert_eq!(
            last.tokens,
            b"go\n".iter().map(|&b| b as u32).collect::<Vec<_>>()
        );
    }
    // ALOHA sends 14 state values: the demo-sized policy takes 8, and says so.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let aloha = example_observation(&KeyMap::aloha(), &[0.0; 14], "fold");
    let e = c.infer(&aloha).await.unwrap_err().to_string();
    assert!(e.contains("has 14 values, the policy expects 8"), "{e}");

    // A custom map: nested keys, a default prompt.
    let custom = KeyMap {
        name: "mine".into(),
        state: vec!["robot/joints".into(), "robot/gripper".into()],
        images: vec![],
        prompt: "task".into(),
        default_prompt: Some("do it".into()),
        noise: "noise".into(),
    };
    let json = serde_json::to_string(&custom).unwrap();
    let path = std::env::temp_dir().join(format!("flashvla-keys-{}.json", std::process::id()));
    std::fs::write(&path, json).unwrap();
    let choice = KeyChoice::parse(path.to_str().unwrap()).unwrap();
    let (url2, _) = start(worker, quiet(choice)).await;
    let mut c = PolicyClient::connect(&url2).await.unwrap();
    let robot = msgpack::map(vec![
        ("joints", msgpack::ndarray_f32(&[7], &st[..7])),
        ("gripper", Value::from(st[7] as f64)),
    ]);
    c.infer(&msgpack::map(vec![("robot", robot)]))
        .await
        .unwrap();
    let last = seen.lock().unwrap().last().cloned().unwrap();
    assert_eq!(last.state, st);
    assert_eq!(last.tokens[..5], [100, 111, 32, 105, 116]); // "do it"
    assert!(KeyChoice::parse("/no/such/keys.json").is_err());
}

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// A LIBERO observation with `key` replaced by `v` (or removed when `v` is None).
fn libero_with(key: &str, v: Option<Value>) -> Value {
    let obs = example_observation(&KeyMap::libero(), &[0.1; 8], "x");
    let mut m: Vec<(Value, Value)> = obs
        .as_map()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.as_str() != Some(key))
        .cloned()
        .collect();
    if let Some(v) = v {
        m.push((Value::from(key), v));
    }
    Value::Map(m)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_an_error_frame_and_close_1011_and_the_server_carries_on() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        max_message_bytes: 1 << 20,
        ..quiet(KeyChoice::Auto)
    };
    let (url, stats) = start(worker, opts).await;
    let raw_state = |dtype: &str, data: Vec<u8>, shape: Vec<u64>| {
        Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(data)),
            (bin("dtype"), Value::from(dtype)),
            (
                bin("shape"),
                Value::Array(shape.into_iter().map(Value::from).collect()),
            ),
        ])
    };
    let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("truncated map", vec![0x85, 0xa1], "not valid msgpack"),
        (
            "truncated observation",
            {
                let f = msgpack::encode(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"));
                f[..f.len() / 2].to_vec()
            },
            "not valid msgpack",
        ),
        (
            "trailing bytes",
            [msgpack::encode(&Value::from(1)), vec![1]].concat(),
            "after its msgpack value",
        ),
        (
            "not a map",
            msgpack::encode(&Value::from(7)),
            "must be a msgpack map",
        ),
        (
            "no known keys",
            msgpack::encode(&msgpack::map(vec![("prompt", Value::from("x"))])),
            "no known key set",
        ),
        (
            "missing prompt",
            msgpack::encode(&libero_with("prompt", None)),
            "missing key `prompt`",
        ),
        (
            "prompt not a string",
            msgpack::encode(&libero_with("prompt", Some(Value::from(3)))),
            "must be a string",
        ),
        (
            "state of 9",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(msgpack::ndarray_f32(&[9], &[0.0; 9])),
            )),
            "has 9 values, the policy expects 8",
        ),
        (
            "state NaN",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(msgpack::ndarray_f32(&[8], &[f32::NAN; 8])),
            )),
            "element 0 is NaN",
        ),
        (
            "state a string",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(Value::from("eight")),
            )),
            "expected a numeric array",
        ),
        (
            "state big-endian",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(raw_state(">f4", f32s(&[0.0; 8]), vec![8])),
            )),
            "big-endian",
        ),
        (
            "state short data",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(raw_state("<f4", f32s(&[0.0; 7]), vec![8])),
            )),
            "needs 32 bytes",
        ),
        (
            "state complex",
            msgpack::encode(&libero_with(
                "observation/state",
                Some(raw_state("<c8", vec![0; 64], vec![8])),
            )),
            "unsupported array dtype",
        ),
        (
            "image 2-d",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(msgpack::ndarray_u8(&[4, 4], &[0; 16])),
            )),
            "expected [H, W, 3] or [3, H, W]",
        ),
        (
            "image int32",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(raw_state("<i4", vec![0; 4 * 12], vec![2, 2, 3])),
            )),
            "expected uint8 or float",
        ),
        (
            "image NaN",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(msgpack::ndarray_f32(&[2, 2, 3], &[f32::NAN; 12])),
            )),
            "NaN or Inf",
        ),
        (
            "noise wrong shape",
            msgpack::encode(&libero_with(
                "noise",
                Some(msgpack::ndarray_f32(&[2, 2], &[0.0; 4])),
            )),
            "expected float [8, 2]",
        ),
        ("oversized frame", vec![0x90; 2 << 20], "too large"),
    ];
    for (name, frame, needle) in cases {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        c.socket()
            .send(Message::Binary(frame.into()))
            .await
            .unwrap();
        expect_error_frame(&mut c, needle).await;
        eprintln!("{name}: ok");
    }
    // Text frames are not part of the protocol.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    c.socket()
        .send(Message::Text("hello".into()))
        .await
        .unwrap();
    expect_error_frame(&mut c, "text frames").await;
    // Lock-step: a second frame before the reply fails the request.
    let (worker, _) = scripted(Some(Duration::from_millis(300)));
    let (slow, _) = start(worker, quiet(KeyChoice::Auto)).await;
    let mut c = PolicyClient::connect(&slow).await.unwrap();
    let frame = msgpack::encode(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"));
    c.socket()
        .send(Message::Binary(frame.clone().into()))
        .await
        .unwrap();
    c.socket()
        .send(Message::Binary(frame.into()))
        .await
        .unwrap();
    expect_error_frame(&mut c, "lock-step").await;

    // After all that, a well-formed client is served.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let r = c
        .infer(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"))
        .await
        .unwrap();
    assert_eq!(actions(&r).0, vec![8, 2]);
    let s = stats
        .failed_requests
        .load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(s, 19);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pings_are_answered_while_an_inference_runs_and_a_vanished_client_is_harmless() {
    let (worker, seen) = scripted(Some(Duration::from_millis(400)));
    let (url, _) = start(Arc::clone(&worker), quiet(KeyChoice::Auto)).await;
    let frame = msgpack::encode(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"));
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let t = Instant::now();
    c.socket()
        .send(Message::Binary(frame.clone().into()))
        .await
        .unwrap();
    c.socket()
        .send(Message::Ping(b"are you there".to_vec().into()))
        .await
        .unwrap();
    match c.socket().next().await {
        Some(Ok(Message::Pong(p))) => assert_eq!(&p[..], b"are you there"),
        other => panic!("expected the pong first, got {other:?}"),
    }
    assert!(
        t.elapsed() < Duration::from_millis(350),
        "the pong waited for the inference"
    );
    match c.socket().next().await {
        Some(Ok(Message::Binary(_))) => {}
        other => panic!("expected the result, got {other:?}"),
    }
    // A client that sends a request and vanishes: nothing breaks, the next client is served.
    let mut gone = PolicyClient::connect(&url).await.unwrap();
    gone.socket()
        .send(Message::Binary(frame.clone().into()))
        .await
        .unwrap();
    drop(gone);
    let mut c2 = PolicyClient::connect(&url).await.unwrap();
    c2.infer(&example_observation(&KeyMap::libero(), &[0.2; 8], "y"))
        .await
        .unwrap();
    assert!(seen.lock().unwrap().len() >= 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_connection_is_its_own_episode() {
    let worker = demo_worker();
    let cold = worker.info().cold_inferences;
    let (url, _) = start(worker, quiet(KeyChoice::Fixed(KeyMap::libero()))).await;
    let mut a = PolicyClient::connect(&url).await.unwrap();
    let mut b = PolicyClient::connect(&url).await.unwrap();
    let obs = |k| example_observation(&KeyMap::libero(), &state8(k), "stack");
    let mut ra = Vec::new();
    for k in 0..cold + 2 {
        ra.push(a.infer(&obs(k)).await.unwrap());
    }
    // B starts cold while A streams, and, fed the same observations, makes the same actions.
    for (k, r) in ra.iter().enumerate() {
        let rb = b.infer(&obs(k)).await.unwrap();
        assert_eq!(field(&rb, "hold").as_bool(), Some(k < cold));
        assert_eq!(actions(&rb).1, actions(r).1, "request {k}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn soak_5000_requests_well_formed_and_memory_flat() {
    let (worker, _) = scripted(None);
    let (url, _) = start(worker, quiet(KeyChoice::Auto)).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let frame = msgpack::encode(&example_observation(&KeyMap::libero(), &[0.3; 8], "soak"));
    let mut rss_after_warmup = 0;
    for i in 0..5000 {
        let r = c.infer_bytes(frame.clone()).await.unwrap();
        let (shape, a) = actions(&r);
        assert_eq!(shape, vec![8, 2]);
        assert!(a.iter().all(|x| x.is_finite()));
        assert_eq!(field(&r, "inference_index").as_u64(), Some(i + 1));
        if i == 500 {
            rss_after_warmup = rss_kib();
        }
    }
    let grown = rss_kib().saturating_sub(rss_after_warmup);
    assert!(
        grown < 16 * 1024,
        "RSS grew by {grown} KiB over 4,500 requests"
    );
}

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/self/status")
}

/// A fast stand-in policy (8 × 2 actions echoing the state) that records what it was fed.
struct Echo {
    delay: Option<Duration>,
    seen: Arc<Mutex<Vec<Observation>>>,
    count: std::collections::HashMap<SessionId, u64>,
}

impl Sessions for Echo {
    fn infer(&mut self, id: SessionId, _seed: u64, req: &InferRequest) -> Result<InferReply> {
        if let Some(d) = self.delay {
            std::thread::sleep(d);
        }
        self.seen.lock().unwrap().push(req.obs.clone());
        let n = self.count.entry(id).or_default();
        *n += 1;
        Ok(InferReply {
            actions: (0..16).map(|i| req.obs.state[i % 8]).collect(),
            rows: 8,
            action_dim: 2,
            hold: false,
            index: *n,
            infer: Duration::from_micros(5),
            finished: Instant::now(),
        })
    }
    fn reset(&mut self, id: SessionId) -> Result<()> {
        self.count.remove(&id);
        Ok(())
    }
    fn close(&mut self, id: SessionId) {
        self.count.remove(&id);
    }
}

fn scripted(delay: Option<Duration>) -> (Arc<PolicyWorker>, Arc<Mutex<Vec<Observation>>>) {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let s = Arc::clone(&seen);
    let info = PolicyInfo::custom("echo", 8, 2, 8);
    let w = PolicyWorker::spawn_custom(info, move || Echo {
        delay,
        seen: s,
        count: Default::default(),
    })
    .unwrap();
    (w, seen)
}

/// A real LeRobot checkpoint behind the server: the request's images go through the vision
/// tower and the task through the checkpoint's tokenizer (for π0.5 with the normalised state
/// binned into the prompt), and the actions equal what LeRobot itself produced for the same
/// observation and noise.
async fn serves_a_lerobot_fixture(name: &str, cameras: &[&str]) {
    let dir = format!(
        "{}/tests/fixtures/lerobot/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    let worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir.clone().into()),
        Backend::Gpu,
    ))
    .unwrap();
    assert!(worker.info().preprocessor.has_tokenizer());
    let keys = KeyMap {
        name: "tiny".into(),
        state: vec!["state".into()],
        images: cameras
            .iter()
            .map(|c| flashvla::serve::keys::ImageKey {
                key: format!("cam_{c}"),
                camera: c.to_string(),
            })
            .collect(),
        prompt: "prompt".into(),
        default_prompt: None,
        noise: "noise".into(),
    };
    let (url, _) = start(worker, quiet(KeyChoice::Fixed(keys))).await;
    let read = |file: &str| std::fs::read(format!("{dir}/{file}")).unwrap();
    let f32s = |bytes: &[u8], name: &str| -> (Vec<usize>, Vec<f32>) {
        let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
        let t = st.tensor(name).unwrap();
        let v = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (t.shape().to_vec(), v)
    };
    let inputs = read("inputs.safetensors");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&inputs).unwrap();
    let task = meta.metadata().as_ref().unwrap()["task"].clone();
    let (_, state) = f32s(&inputs, "observation.state");
    let (nshape, noise) = f32s(&inputs, "noise");
    let mut fields = vec![
        (
            "state".to_string(),
            msgpack::ndarray_f32(&[state.len()], &state),
        ),
        ("prompt".to_string(), Value::from(task.as_str())),
        ("noise".to_string(), msgpack::ndarray_f32(&nshape, &noise)),
    ];
    for c in cameras {
        let (shape, img) = f32s(&inputs, &format!("observation.images.{c}"));
        fields.push((format!("cam_{c}"), msgpack::ndarray_f32(&shape, &img)));
    }
    let obs = Value::Map(
        fields
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    );
    let mut c = PolicyClient::connect(&url).await.unwrap();
    assert_eq!(field(&c.metadata, "uses_images").as_bool(), Some(true));
    let r = c.infer(&obs).await.unwrap();
    let (shape, got) = actions(&r);
    assert_eq!(shape, vec![6, 4]);
    let (_, want) = f32s(&read("outputs.safetensors"), "action");
    let err = got
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 1e-4,
        "{name}: served actions vs LeRobot: max abs err {err}"
    );
    // The fixture's LeRobot run without its side camera (empty_cameras = 1): the same request
    // without that image gives LeRobot's chunk for its empty image.
    if let Ok(want) = safetensors::SafeTensors::deserialize(&read("outputs.safetensors"))
        .unwrap()
        .tensor("no_side.action")
        .map(|t| {
            t.data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect::<Vec<f32>>()
        })
    {
        let Value::Map(mut m) = obs.clone() else {
            unreachable!()
        };
        m.retain(|(k, _)| k.as_str() != Some("cam_side"));
        let r = c.infer(&Value::Map(m)).await.unwrap();
        let (_, got) = actions(&r);
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-4,
            "{name} without the side camera: max abs err {err}"
        );
    }
    // Without the images the request fails by name.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let no_img = msgpack::map(vec![
        ("state", msgpack::ndarray_f32(&[state.len()], &state)),
        ("prompt", Value::from("x")),
    ]);
    let e = c.infer(&no_img).await.unwrap_err().to_string();
    let want = format!("missing camera `observation.images.{}`", cameras[0]);
    assert!(e.contains(&want), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_a_lerobot_smolvla_checkpoint_with_images_and_its_tokenizer() {
    serves_a_lerobot_fixture("smolvla_tiny", &["top"]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_a_lerobot_pi05_checkpoint_with_two_cameras_and_the_state_in_the_prompt() {
    serves_a_lerobot_fixture("pi05_tiny", &["top", "side"]).await;
}
