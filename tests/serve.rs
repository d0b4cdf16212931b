//! The openpi-protocol server, driven in-process by a websocket client: the metadata frame,
//! lock-step results equal to a directly driven `Streamer`, `/healthz`, the key sets, error frames
//! with close code 1011 for every kind of bad request (and the server carrying on), pings during
//! inference, clients vanishing mid-request, per-connection episodes, and a 5,000-request soak;
//! HTTP requests that are not upgrades get status lines (405, 404, 426, 431, 400), close frames
//! are echoed, and protocol violations close with 1002.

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
            "expected floats in [0, 1] or uint8, as [H, W, 3] or [3, H, W]",
        ),
        (
            "image int32 past 255",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(raw_state(
                    "<i4",
                    [[0i32; 5].as_slice(), &[300], &[0; 6]]
                        .concat()
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                    vec![2, 2, 3],
                )),
            )),
            "`observation/image` element 5 is 300; an integer image holds pixel values 0..=255",
        ),
        (
            "image bool",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(raw_state("|b1", vec![0; 12], vec![2, 2, 3])),
            )),
            "camera `observation/image` is bool [2, 2, 3]; expected floats",
        ),
        (
            "image NaN",
            msgpack::encode(&libero_with(
                "observation/image",
                Some(msgpack::ndarray_f32(&[2, 2, 3], &[f32::NAN; 12])),
            )),
            "`observation/image` element 0 is NaN (images hold finite values in [0, 1])",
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
    assert_eq!(s, 20);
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

/// RSS belongs to the whole process, and the other tests of this binary run beside this one and
/// allocate (it failed with 21 MB of their growth while passing alone): the test re-runs itself in
/// a child process of this test binary, alone, and the child does the soak.
#[test]
fn soak_5000_requests_well_formed_and_memory_flat() {
    const CHILD: &str = "FLASHVLA_SOAK_CHILD";
    if std::env::var_os(CHILD).is_some() {
        return tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap()
            .block_on(soak_5000_body());
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "soak_5000_requests_well_formed_and_memory_flat",
            "--nocapture",
        ])
        .env(CHILD, "1")
        .output()
        .unwrap();
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "the soak failed:\n{log}");
    assert!(log.contains("1 passed"), "the soak did not run:\n{log}");
}

async fn soak_5000_body() {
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

// ---- Hardening (issue 14) and episodes inside one connection (issue 13, item 5) ----

/// One connection, three episodes: the first streams from its cold start; `reset: true` on an
/// observation starts the second before that observation is used; the control frame
/// `{"__ctrl__": "episode_start"}` (acknowledged with a map) starts the third. Same inputs, same
/// actions, bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episodes_inside_one_connection_reproduce_bit_for_bit() {
    let worker = demo_worker();
    let cold = worker.info().cold_inferences;
    let (url, stats) = start(worker, quiet(KeyChoice::Fixed(KeyMap::libero()))).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let advertised = field(&c.metadata, "episode_reset")
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(
        advertised,
        vec![Value::from("reset"), Value::from("__ctrl__:episode_start")]
    );
    let obs = |k: usize, reset: Option<bool>| {
        let Value::Map(mut m) = example_observation(&KeyMap::libero(), &state8(k), "stack") else {
            unreachable!()
        };
        // `true` as openpi's packer sends `np.bool_(True)` (a numpy scalar), `false` plain.
        if let Some(r) = reset {
            let v = if r {
                np_scalar(Value::from(true), "|b1")
            } else {
                Value::from(false)
            };
            m.push((Value::from("reset"), v));
        }
        Value::Map(m)
    };
    let steps = cold + 3;
    async fn episode(
        c: &mut PolicyClient,
        obs: &dyn Fn(usize, Option<bool>) -> Value,
        steps: usize,
        cold: usize,
        first_reset: bool,
    ) -> Vec<Vec<f32>> {
        let mut out = Vec::new();
        for k in 0..steps {
            let reset = (k == 0 && first_reset).then_some(true).or(Some(false));
            let r = c.infer(&obs(k, reset)).await.unwrap();
            assert_eq!(field(&r, "hold").as_bool(), Some(k < cold), "request {k}");
            assert_eq!(field(&r, "inference_index").as_u64(), Some(k as u64 + 1));
            out.push(actions(&r).1);
        }
        out
    }
    let first = episode(&mut c, &obs, steps, cold, false).await;
    let second = episode(&mut c, &obs, steps, cold, true).await;
    assert_eq!(first, second, "reset: true");
    let ack = c
        .infer(&msgpack::map(vec![(
            "__ctrl__",
            Value::from("episode_start"),
        )]))
        .await
        .unwrap();
    assert_eq!(field(&ack, "__ctrl__").as_str(), Some("ack"));
    assert_eq!(field(&ack, "episode_start").as_bool(), Some(true));
    let third = episode(&mut c, &obs, steps, cold, false).await;
    assert_eq!(first, third, "__ctrl__: episode_start");
    // Without a reset the stream goes on: the next request is not a cold one.
    let r = c.infer(&obs(0, None)).await.unwrap();
    assert_eq!(field(&r, "hold").as_bool(), Some(false));
    assert_eq!(stats.episode_resets.load(Relaxed), 2);
    // Malformed control frames and reset values are refused by name.
    for (frame, needle) in [
        (
            msgpack::map(vec![("__ctrl__", Value::from("reboot\nnow"))]),
            "unknown control frame \"reboot\\\\nnow\"",
        ),
        (
            msgpack::map(vec![
                ("__ctrl__", Value::from("episode_start")),
                ("x", Value::from(1)),
            ]),
            "holds only `__ctrl__`",
        ),
        (
            obs_with_reset_value(Value::from(1)),
            "`reset` must be a bool",
        ),
        (
            obs_with_reset_value(np_scalar(Value::from(1), "<i8")),
            "`reset` must be a bool",
        ),
    ] {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        let e = c.infer(&frame).await.unwrap_err().to_string();
        assert!(e.contains(needle), "{e}");
    }
}

/// A numpy scalar as openpi's msgpack-numpy packs it.
fn np_scalar(data: Value, dtype: &str) -> Value {
    Value::Map(vec![
        (bin("__npgeneric__"), Value::Boolean(true)),
        (bin("data"), data),
        (bin("dtype"), Value::from(dtype)),
    ])
}

/// Issue 26: integer states reach the policy exactly or are refused by key and value (a
/// uint64 2^64 - 1 used to arrive as -1.0), numpy scalars count as numbers, and an f64 past
/// f32's range is reported as itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn integer_and_numpy_scalar_states_are_exact_or_refused_by_value() {
    let (worker, seen) = scripted(None);
    let (url, _) = start(worker, quiet(KeyChoice::Fixed(KeyMap::libero()))).await;
    let u64s = |v: &[u64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let nd = |dtype: &str, data: Vec<u8>| {
        Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(data)),
            (bin("dtype"), Value::from(dtype)),
            (bin("shape"), Value::Array(vec![Value::from(8u64)])),
        ])
    };
    // Exact: uint64s f32 holds, a list of numpy scalars and plain ints.
    let big = [1u64 << 40, 16_777_216, 0, 1, 2, 3, 4, 5];
    let lists = Value::Array(vec![
        np_scalar(Value::F64(0.5), "<f4"),
        np_scalar(Value::from(u64::MAX - (1 << 40) + 1), "<u8"),
        Value::from(-3),
        np_scalar(Value::from(true), "|b1"),
        Value::from(4),
        Value::F32(0.25),
        Value::from(1u64 << 63),
        Value::from(7),
    ]);
    for (state, want) in [
        (nd("<u8", u64s(&big)), big.map(|v| v as f32).to_vec()),
        (
            lists,
            vec![
                0.5,
                2f32.powi(64) - 2f32.powi(40),
                -3.0,
                1.0,
                4.0,
                0.25,
                2f32.powi(63),
                7.0,
            ],
        ),
    ] {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        c.infer(&libero_with("observation/state", Some(state)))
            .await
            .unwrap();
        assert_eq!(seen.lock().unwrap().last().unwrap().state, want);
    }
    // Not exact: refused naming the key, the element and the value.
    let mut eight = [0u64; 8];
    eight[3] = u64::MAX;
    let f64s = [0.0f64, 1e300, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut list = vec![Value::from(0); 8];
    list[6] = Value::from(u64::MAX);
    let mut odd = vec![Value::from(0); 8];
    odd[2] = np_scalar(Value::from(16_777_217), "<i8");
    for (state, needle) in [
        (
            nd("<u8", u64s(&eight)),
            "`observation/state` element 3 is 18446744073709551615, an integer f32 cannot hold exactly",
        ),
        (
            nd("<i8", u64s(&[i64::MAX as u64; 8])),
            "element 0 is 9223372036854775807",
        ),
        (
            nd("<f8", f64s.iter().flat_map(|x| x.to_le_bytes()).collect()),
            "`observation/state` element 1 is 1e300, beyond f32's range",
        ),
        (Value::Array(list), "element 6 is 18446744073709551615"),
        (Value::Array(odd), "element 2 is 16777217"),
    ] {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        let e = c
            .infer(&libero_with("observation/state", Some(state)))
            .await
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{e}");
    }
}

fn obs_with_reset_value(v: Value) -> Value {
    let Value::Map(mut m) = example_observation(&KeyMap::libero(), &state8(0), "x") else {
        unreachable!()
    };
    m.push((Value::from("reset"), v));
    Value::Map(m)
}

use std::sync::atomic::Ordering::Relaxed;

/// A backend whose every third chunk is NaN: the reply is an error frame, never numbers.
struct NanEvery3(u64);
impl Sessions for NanEvery3 {
    fn infer(&mut self, _: SessionId, _: u64, _: &InferRequest) -> Result<InferReply> {
        self.0 += 1;
        let v = if self.0.is_multiple_of(3) {
            f32::NAN
        } else {
            0.5
        };
        Ok(InferReply {
            actions: vec![v; 16],
            rows: 8,
            action_dim: 2,
            hold: false,
            index: self.0,
            infer: Duration::from_micros(5),
            finished: Instant::now(),
        })
    }
    fn reset(&mut self, _: SessionId) -> Result<()> {
        Ok(())
    }
    fn close(&mut self, _: SessionId) {}
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unsafe_chunk_is_served_as_an_error_frame_not_numbers() {
    let info = PolicyInfo::custom("nan", 8, 2, 8);
    let worker = PolicyWorker::spawn_custom(info, || NanEvery3(0)).unwrap();
    let (url, stats) = start(worker, quiet(KeyChoice::Auto)).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let o = example_observation(&KeyMap::libero(), &[0.1; 8], "x");
    c.infer(&o).await.unwrap();
    c.infer(&o).await.unwrap();
    let frame = msgpack::encode(&o);
    c.socket()
        .send(Message::Binary(frame.into()))
        .await
        .unwrap();
    expect_error_frame(
        &mut c,
        "unsafe actions withheld: action row 0, dim 0 is NaN",
    )
    .await;
    assert_eq!(stats.failed_requests.load(Relaxed), 1);
    // The server carries on.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    assert_eq!(actions(&c.infer(&o).await.unwrap()).1, vec![0.5; 16]);
}

fn hardened(keys: KeyChoice) -> ServeOptions {
    ServeOptions {
        handshake_timeout: Duration::from_millis(400),
        read_timeout: Duration::from_millis(400),
        idle_timeout: Duration::from_secs(2),
        write_timeout: Duration::from_secs(2),
        ..quiet(keys)
    }
}

async fn healthz(addr: &str) -> String {
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    tcp.read_to_string(&mut body).await.unwrap();
    body
}

/// 150 sockets that never speak, and 50 that stop halfway through their upgrade request, used
/// to starve `accept` and healthz. Now the pending sockets are capped (the oldest pushed out for
/// each newcomer) and time out: healthz and a real client get through at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_half_upgraded_sockets_cannot_starve_accept_or_healthz() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        max_pending: 16,
        ..hardened(KeyChoice::Auto)
    };
    let (url, stats) = start(worker, opts).await;
    let addr = url.trim_start_matches("ws://").to_string();
    let mut hostile = Vec::new();
    for i in 0..200 {
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        if i >= 150 {
            s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnec")
                .await
                .unwrap();
        }
        hostile.push(s);
    }
    let t = Instant::now();
    let body = healthz(&addr).await;
    assert!(body.starts_with("HTTP/1.1 200 OK"), "{body}");
    let mut c = PolicyClient::connect(&url).await.unwrap();
    c.infer(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"))
        .await
        .unwrap();
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    assert!(stats.pushed_out.load(Relaxed) >= 150);
    // The server holds at most its pending cap, not 200 sockets; after the handshake timeout
    // every hostile socket has been closed by the server.
    assert!(stats.open_sockets.load(Relaxed) <= 16 + 2);
    tokio::time::sleep(Duration::from_millis(800)).await;
    for mut s in hostile {
        let mut b = [0u8; 64];
        let n = tokio::time::timeout(Duration::from_secs(1), s.read(&mut b)).await;
        assert!(
            matches!(n, Ok(Ok(0)) | Ok(Err(_))),
            "a hostile socket is still open: {n:?}"
        );
    }
    assert_eq!(
        stats.open_sockets.load(Relaxed),
        1,
        "only the good client is left"
    );
}

/// The raw socket under a client, to send frames byte by byte.
fn raw(c: &mut PolicyClient) -> &mut tokio::net::TcpStream {
    match c.socket().get_mut() {
        tokio_tungstenite::MaybeTlsStream::Plain(s) => s,
        _ => unreachable!("plain ws:// in tests"),
    }
}

/// The header of a masked binary frame of `len` bytes (clients must mask).
fn frame_header(len: u64) -> Vec<u8> {
    let mut h = vec![0x82, 0x80 | 127];
    h.extend(len.to_be_bytes());
    h.extend([1, 2, 3, 4]);
    h
}

async fn expect_close(c: &mut PolicyClient, code: CloseCode, within: Duration) -> String {
    let t = Instant::now();
    loop {
        match tokio::time::timeout(within, c.socket().next()).await {
            Ok(Some(Ok(Message::Close(Some(f))))) => {
                assert_eq!(f.code, code, "{f:?}");
                assert!(t.elapsed() <= within);
                return f.reason.to_string();
            }
            Ok(Some(Ok(Message::Text(t)))) => panic!("unexpected error frame {t}"),
            Ok(Some(Ok(_))) => continue,
            other => panic!("expected close {code:?}, got {other:?}"),
        }
    }
}

/// A frame that starts and then stalls used to be held forever; now it has the read timeout
/// to arrive (pings around it do not reset that clock), and partly received bytes over all
/// connections have a budget.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_frame_is_cut_by_the_read_timeout_and_partial_frames_have_a_budget() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        max_message_bytes: 512 << 10,
        max_buffered_bytes: 600 << 10,
        ..hardened(KeyChoice::Auto)
    };
    let (url, _) = start(worker, opts).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let mut bytes = frame_header(100 << 10);
    bytes.extend([0u8; 10]);
    raw(&mut c).write_all(&bytes).await.unwrap();
    let reason = expect_close(&mut c, CloseCode::Policy, Duration::from_secs(2)).await;
    assert!(reason.contains("longer than 400ms"), "{reason}");

    // A client that pings (as openpi-client does every 20 s) while idle is not cut by it.
    let mut idle = PolicyClient::connect(&url).await.unwrap();
    for _ in 0..6 {
        idle.socket()
            .send(Message::Ping(b"hi".to_vec().into()))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(150)).await;
    }
    idle.infer(&example_observation(&KeyMap::libero(), &[0.1; 8], "x"))
        .await
        .unwrap();

    // Two clients each holding 400 KiB of an unfinished 500 KiB frame: the second passes the
    // 600 KiB budget and is refused with an error frame.
    let mut a = PolicyClient::connect(&url).await.unwrap();
    let mut b = PolicyClient::connect(&url).await.unwrap();
    let mut part = frame_header(500 << 10);
    part.extend(vec![0u8; 400 << 10]);
    raw(&mut a).write_all(&part).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    raw(&mut b).write_all(&part).await.unwrap();
    expect_error_frame(&mut b, "budget").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_connection_is_closed_after_the_idle_timeout() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        idle_timeout: Duration::from_millis(300),
        ..hardened(KeyChoice::Auto)
    };
    let (url, stats) = start(worker, opts).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let reason = expect_close(&mut c, CloseCode::Away, Duration::from_secs(2)).await;
    assert!(reason.contains("idle"), "{reason}");
    assert!(stats.timeouts.load(Relaxed) >= 1);
}

/// 16 idle sessions that made one request each used to lock every other client out ("too many
/// open sessions"). When every session is taken, a newcomer now evicts the one idle longest
/// (once it has been idle `evict_idle_after`); before that it is refused with 503.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_sessions_are_evicted_for_newcomers_when_every_session_is_taken() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        max_connections: 16,
        evict_idle_after: Duration::from_millis(300),
        ..hardened(KeyChoice::Auto)
    };
    let (url, stats) = start(worker, opts).await;
    let o = example_observation(&KeyMap::libero(), &[0.1; 8], "x");
    let mut squatters = Vec::new();
    for _ in 0..16 {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        c.infer(&o).await.unwrap();
        squatters.push(c);
    }
    // Full, nobody idle long enough: refused at the upgrade.
    let e = PolicyClient::connect(&url).await.err().unwrap().to_string();
    assert!(e.contains("503"), "{e}");
    assert_eq!(stats.refused.load(Relaxed), 1);
    tokio::time::sleep(Duration::from_millis(400)).await;
    let mut newcomer = PolicyClient::connect(&url).await.unwrap();
    newcomer.infer(&o).await.unwrap();
    assert_eq!(stats.evicted.load(Relaxed), 1);
    // The oldest squatter was told why.
    let reason = expect_close(&mut squatters[0], CloseCode::Again, Duration::from_secs(2)).await;
    assert!(reason.contains("evicted"), "{reason}");
}

/// A msgpack bomb (16 Mi nils in a 16 MiB frame would take ~600 MB as values) is refused by the
/// element budget before anything is built.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_msgpack_bomb_is_refused_by_the_element_budget() {
    let (worker, _) = scripted(None);
    let (url, _) = start(worker, quiet(KeyChoice::Auto)).await;
    let n = 16usize << 20;
    let mut bomb = vec![0xdd];
    bomb.extend((n as u32).to_be_bytes());
    bomb.extend(std::iter::repeat_n(0xc0u8, n));
    let hwm0 = vm_hwm_kib();
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let t = Instant::now();
    c.socket().send(Message::Binary(bomb.into())).await.unwrap();
    expect_error_frame(&mut c, "more than 262144 msgpack values").await;
    assert!(t.elapsed() < Duration::from_secs(5));
    // Peak memory: the frame itself (and the client's copy), not values built from it.
    let grown = vm_hwm_kib().saturating_sub(hwm0);
    assert!(grown < 200 * 1024, "peak RSS grew by {grown} KiB");
    // A frame claiming more values than it has bytes fails at once.
    let mut c = PolicyClient::connect(&url).await.unwrap();
    c.socket()
        .send(Message::Binary(
            vec![0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0].into(),
        ))
        .await
        .unwrap();
    expect_error_frame(&mut c, "claims 4294967295 values").await;
}

fn vm_hwm_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM in /proc/self/status")
}

/// Error frames and log lines echo client key names: 100,000 keys gave a multi-megabyte line
/// and `\n` in a key forged log lines. Now they are escaped, cut and counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn error_frames_escape_and_cut_client_controlled_key_names() {
    let (worker, _) = scripted(None);
    let (url, _) = start(worker, quiet(KeyChoice::Auto)).await;
    let mut m: Vec<(Value, Value)> = vec![(
        Value::from("evil\nflashvla serve: forged line"),
        Value::from(1),
    )];
    for i in 0..100_000 {
        m.push((Value::from(format!("k{i}")), Value::Nil));
    }
    let mut c = PolicyClient::connect(&url).await.unwrap();
    c.socket()
        .send(Message::Binary(msgpack::encode(&Value::Map(m)).into()))
        .await
        .unwrap();
    let text = match c.socket().next().await {
        Some(Ok(Message::Text(t))) => t.to_string(),
        other => panic!("{other:?}"),
    };
    assert!(text.contains("no known key set"), "{text}");
    assert!(
        text.contains("evil\\nflashvla serve: forged line"),
        "{text}"
    );
    assert!(text.contains("and 99985 more"), "{text}");
    assert!(!text.contains('\n'));
    assert!(text.len() < 2048, "{} bytes", text.len());
}

fn request_with(url: &str, headers: &[(&str, &str)]) -> tungstenite::handshake::client::Request {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut r = url.into_client_request().unwrap();
    for (k, v) in headers {
        let name = tungstenite::http::HeaderName::from_bytes(k.as_bytes()).unwrap();
        r.headers_mut().insert(name, v.parse().unwrap());
    }
    r
}

async fn connect_status(url: &str, headers: &[(&str, &str)]) -> std::result::Result<(), String> {
    match tokio_tungstenite::connect_async(request_with(url, headers)).await {
        Ok(_) => Ok(()),
        Err(tungstenite::Error::Http(r)) => Err(r.status().as_u16().to_string()),
        Err(e) => Err(e.to_string()),
    }
}

use tokio_tungstenite::tungstenite;

/// Any web page in a browser on the robot's computer could open ws://127.0.0.1:8000: browsers
/// always send Origin, so a request carrying one is refused unless that origin is allowed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_origins_are_refused_unless_allowed() {
    let (worker, _) = scripted(None);
    let (url, stats) = start(Arc::clone(&worker), quiet(KeyChoice::Auto)).await;
    let evil = [("Origin", "https://evil.example")];
    assert_eq!(connect_status(&url, &evil).await, Err("403".into()));
    assert_eq!(connect_status(&url, &[]).await, Ok(()));
    assert_eq!(stats.refused.load(Relaxed), 1);
    let opts = ServeOptions {
        allowed_origins: vec!["http://localhost:3000".into()],
        ..quiet(KeyChoice::Auto)
    };
    let (url, _) = start(worker, opts).await;
    assert_eq!(
        connect_status(&url, &[("Origin", "http://localhost:3000")]).await,
        Ok(())
    );
    assert_eq!(connect_status(&url, &evil).await, Err("403".into()));
}

/// The optional shared secret: openpi-client's `api_key` header, or a bearer token.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_optional_token_is_required_when_set() {
    let (worker, _) = scripted(None);
    let opts = ServeOptions {
        token: Some("s3cret".into()),
        ..quiet(KeyChoice::Auto)
    };
    let (url, _) = start(worker, opts).await;
    assert_eq!(connect_status(&url, &[]).await, Err("401".into()));
    let wrong = [("Authorization", "Api-Key s3cre")];
    assert_eq!(connect_status(&url, &wrong).await, Err("401".into()));
    for ok in ["Api-Key s3cret", "Bearer s3cret"] {
        assert_eq!(connect_status(&url, &[("Authorization", ok)]).await, Ok(()));
    }
    // Health checks stay open (they reveal nothing).
    assert!(healthz(url.trim_start_matches("ws://"))
        .await
        .starts_with("HTTP/1.1 200"));
}

/// Decoding runs on blocking threads: while one connection's huge frame is decoded, a ping on
/// another connection is answered at once, even with a single reactor thread.
#[tokio::test(flavor = "current_thread")]
async fn decoding_runs_off_the_reactor_thread() {
    let (worker, _) = scripted(None);
    let (url, _) = start(worker, quiet(KeyChoice::Auto)).await;
    // A float image the decoder converts and checks element by element (16 Mi values).
    let side = 2300;
    let img = vec![0.5f32; side * side * 3];
    let Value::Map(mut m) = example_observation(&KeyMap::libero(), &[0.1; 8], "x") else {
        unreachable!()
    };
    m.retain(|(k, _)| k.as_str() != Some("observation/image"));
    m.push((
        Value::from("observation/image"),
        msgpack::ndarray_f32(&[side, side, 3], &img),
    ));
    let frame = msgpack::encode(&Value::Map(m));
    drop(img);
    let mut big = PolicyClient::connect(&url).await.unwrap();
    let mut pinger = PolicyClient::connect(&url).await.unwrap();
    let r = big.infer_bytes(frame.clone()).await.unwrap();
    let decode_ms = msgpack::as_number(field(field(&r, "server_timing"), "infer_ms")).unwrap();
    // Again, with pings meanwhile; the worst pong must beat the decode by far.
    big.socket()
        .send(Message::Binary(frame.into()))
        .await
        .unwrap();
    let mut worst = Duration::ZERO;
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() * 1e3 < decode_ms {
        let t = Instant::now();
        pinger
            .socket()
            .send(Message::Ping(b"p".to_vec().into()))
            .await
            .unwrap();
        match pinger.socket().next().await {
            Some(Ok(Message::Pong(_))) => {}
            other => panic!("{other:?}"),
        }
        worst = worst.max(t.elapsed());
    }
    big.socket().next().await.unwrap().unwrap();
    assert!(
        decode_ms > 20.0,
        "the frame decoded in {decode_ms} ms: too fast to tell"
    );
    assert!(
        worst.as_secs_f64() * 1e3 < decode_ms / 2.0,
        "a pong took {worst:?} while a {decode_ms} ms decode ran"
    );
}

/// The soak with a fault schedule: good clients stream whole episodes (some several in one
/// connection, with `reset: true`) while hostile ones connect and stall, stop halfway through
/// the upgrade, send garbage, text, partial frames, disconnect mid-inference and reconnect.
/// Every good reply must equal, bit for bit, the same episode served alone beforehand.
/// `FLASHVLA_SOAK_SCALE=N` multiplies the load (the README's reliability numbers use 10).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn soak_with_a_fault_schedule_every_good_reply_matches_a_sequential_reference() {
    use flashvla::util::SplitMix;
    let scale: usize = std::env::var("FLASHVLA_SOAK_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    // Room for every good client and every hostile one at once: the soak checks that faults
    // harm nobody else, not the caps (those have their own tests above).
    let max_connections = 32 * scale + 16;
    let mut wopts = WorkerOptions::new(PolicySource::Dir(DEMO.into()), Backend::Cpu);
    wopts.max_sessions = max_connections;
    let worker = PolicyWorker::spawn(wopts).unwrap();
    let cold = worker.info().cold_inferences;
    let steps = cold + 5;
    let opts = ServeOptions {
        max_connections,
        max_pending: 32 * scale + 32,
        handshake_timeout: Duration::from_millis(300),
        read_timeout: Duration::from_millis(300),
        idle_timeout: Duration::from_secs(5),
        ..quiet(KeyChoice::Fixed(KeyMap::libero()))
    };
    let (url, stats) = start(worker, opts).await;
    let addr = url.trim_start_matches("ws://").to_string();
    let episode_obs = |e: usize, k: usize| {
        let state: Vec<f32> = (0..8)
            .map(|i| ((e * 7 + k) as f32 * 0.13 + i as f32).sin())
            .collect();
        example_observation(&KeyMap::libero(), &state, &format!("task {}", e % 5))
    };
    let with_reset = |v: Value| {
        let Value::Map(mut m) = v else { unreachable!() };
        m.push((Value::from("reset"), Value::from(true)));
        Value::Map(m)
    };
    // Good work: clients × episodes each; odd clients run their episodes in one connection.
    let clients = 4 * scale;
    let per_client = 4;
    let episodes = clients * per_client;
    // The sequential reference: each episode alone on a fresh connection.
    let mut reference = Vec::new();
    for e in 0..episodes {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        let mut ep = Vec::new();
        for k in 0..steps {
            ep.push(actions(&c.infer(&episode_obs(e, k)).await.unwrap()).1);
        }
        reference.push(ep);
        c.close().await;
    }
    let reference = Arc::new(reference);
    let mut tasks = tokio::task::JoinSet::new();
    for client in 0..clients {
        let (url, reference) = (url.clone(), Arc::clone(&reference));
        tasks.spawn(async move {
            let mut served = 0usize;
            let mut c = PolicyClient::connect(&url).await.unwrap();
            for j in 0..per_client {
                let e = client * per_client + j;
                let one_connection = client % 2 == 1;
                if !one_connection && j > 0 {
                    c = PolicyClient::connect(&url).await.unwrap();
                }
                for k in 0..steps {
                    let mut o = episode_obs(e, k);
                    if one_connection && j > 0 && k == 0 {
                        o = with_reset(o);
                    }
                    let got = actions(&c.infer(&o).await.unwrap()).1;
                    assert_eq!(got, reference[e][k], "episode {e} request {k}");
                    served += 1;
                }
            }
            ("good requests", served)
        });
    }
    let good_frame = msgpack::encode(&episode_obs(0, 0));
    let mut rng = SplitMix::new(14);
    let kinds = [
        "stall before the upgrade",
        "stop halfway through the upgrade",
        "garbage frame",
        "text frame",
        "partial frame, then stall",
        "disconnect mid-inference",
        "reconnect and request, five times",
        "truncated observation",
        "HEAD, POST or an unknown path",
        "close frame",
        "protocol violation",
    ];
    for f in 0..24 * scale {
        let kind = rng.below(kinds.len());
        let rng_pick = rng.below(3);
        let delay = Duration::from_millis(rng.below(400) as u64);
        let garbage: Vec<u8> = (0..1 + rng.below(4096))
            .map(|_| rng.next_u64() as u8)
            .collect();
        let (url, addr, good) = (url.clone(), addr.clone(), good_frame.clone());
        tasks.spawn(async move {
            tokio::time::sleep(delay).await;
            match kind {
                0 | 1 => {
                    let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
                    if kind == 1 {
                        s.write_all(b"GET / HTTP/1.1\r\nUpgrade: websocket\r\nSec-Web")
                            .await
                            .unwrap();
                    }
                    // The server must close it (handshake timeout or pushed out).
                    let mut b = [0u8; 16];
                    let r = tokio::time::timeout(Duration::from_secs(5), s.read(&mut b)).await;
                    assert!(matches!(r, Ok(Ok(0)) | Ok(Err(_))), "fault {f}: {r:?}");
                }
                8 => {
                    let (head, status): (&[u8], &str) = match rng_pick {
                        0 => (b"HEAD / HTTP/1.1\r\nHost: x\r\n\r\n", "405"),
                        1 => (b"POST / HTTP/1.1\r\nContent-Length: 0\r\n\r\n", "405"),
                        _ => (b"GET /nope HTTP/1.1\r\nHost: x\r\n\r\n", "404"),
                    };
                    let got = http_answer(&addr, head).await;
                    assert!(
                        got.starts_with(&format!("HTTP/1.1 {status} ")),
                        "fault {f}: {got:?}"
                    );
                }
                9 => {
                    let mut c = PolicyClient::connect(&url).await.unwrap();
                    c.socket().send(Message::Close(None)).await.unwrap();
                    match c.socket().next().await {
                        Some(Ok(Message::Close(_))) => {}
                        other => panic!("fault {f}: expected the close echoed, got {other:?}"),
                    }
                }
                10 => {
                    let mut c = PolicyClient::connect(&url).await.unwrap();
                    raw(&mut c)
                        .write_all(&[0xC2, 0x80, 0, 0, 0, 0])
                        .await
                        .unwrap();
                    expect_close(&mut c, CloseCode::Protocol, Duration::from_secs(3)).await;
                }
                2 | 3 | 7 => {
                    let mut c = PolicyClient::connect(&url).await.unwrap();
                    let msg = match kind {
                        2 => Message::Binary([vec![0xc1], garbage].concat().into()),
                        3 => Message::Text("hello".into()),
                        _ => Message::Binary(good[..good.len() / 3].to_vec().into()),
                    };
                    c.socket().send(msg).await.unwrap();
                    match c.socket().next().await {
                        Some(Ok(Message::Text(_))) => {}
                        other => panic!("fault {f}: expected an error frame, got {other:?}"),
                    }
                }
                4 => {
                    let mut c = PolicyClient::connect(&url).await.unwrap();
                    let mut b = frame_header(good.len() as u64);
                    b.extend(&good[..good.len() / 2]);
                    raw(&mut c).write_all(&b).await.unwrap();
                    expect_close(&mut c, CloseCode::Policy, Duration::from_secs(3)).await;
                }
                5 => {
                    let mut c = PolicyClient::connect(&url).await.unwrap();
                    c.socket().send(Message::Binary(good.into())).await.unwrap();
                    drop(c);
                }
                _ => {
                    for _ in 0..5 {
                        let mut c = PolicyClient::connect(&url).await.unwrap();
                        c.infer_bytes(good.clone()).await.unwrap();
                        drop(c);
                    }
                }
            }
            (kinds[kind], 1)
        });
    }
    let mut tally = std::collections::BTreeMap::<&str, usize>::new();
    let t = Instant::now();
    while let Some(r) = tasks.join_next().await {
        let (what, n) = r.expect("a soak task failed");
        *tally.entry(what).or_default() += n;
    }
    assert_eq!(tally["good requests"], episodes * steps);
    let s = |a: &std::sync::atomic::AtomicU64| a.load(Relaxed);
    eprintln!(
        "soak: {} good requests in {episodes} episodes ({clients} clients at once) checked bit-exact against the sequential reference, in {:.1} s; faults injected: {:?}; server: {} requests, {} failed, {} timeouts, {} pushed out, {} episode resets",
        episodes * steps,
        t.elapsed().as_secs_f64(),
        tally.iter().filter(|(k, _)| **k != "good requests").collect::<Vec<_>>(),
        s(&stats.requests),
        s(&stats.failed_requests),
        s(&stats.timeouts),
        s(&stats.pushed_out),
        s(&stats.episode_resets),
    );
    // Nothing left behind: every socket the soak opened has been closed.
    let t = Instant::now();
    while s(&stats.open_sockets) > 0 && t.elapsed() < Duration::from_secs(5) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(s(&stats.open_sockets), 0);
}

/// `request` sent raw; the whole answer, read until the server closes (within 5 s).
async fn http_answer(addr: &str, request: &[u8]) -> String {
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    // The server may answer (and stop reading) before an oversized head is all written.
    let _ = tcp.write_all(request).await;
    let mut got = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(5), tcp.read_to_end(&mut got)).await;
    String::from_utf8_lossy(&got).into_owned()
}

/// A request that is not a websocket upgrade gets a status line (issue 26), not a bare close:
/// 405 for another method (HEAD without a body), 404 for an unknown path, 426 for `/` without
/// the upgrade (or for a websocket version but 13), 431 for an oversized head, 400 for garbage or
/// an upgrade missing what RFC 6455 requires. The server carries on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_that_are_not_upgrades_get_a_status_line() {
    let (url, _) = start(scripted(None).0, hardened(KeyChoice::Auto)).await;
    let addr = url.trim_start_matches("ws://").to_string();
    let head = http_answer(&addr, b"HEAD / HTTP/1.1\r\nHost: x\r\n\r\n").await;
    assert!(
        head.starts_with("HTTP/1.1 405 Method Not Allowed\r\n"),
        "{head}"
    );
    assert!(
        head.contains("\r\nAllow: GET\r\n") && head.ends_with("\r\n\r\n"),
        "{head}"
    );
    let post = http_answer(
        &addr,
        b"POST /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\nhi",
    )
    .await;
    assert!(post.starts_with("HTTP/1.1 405 "), "{post}");
    assert!(post.contains("websocket"), "{post}");
    let missing = http_answer(&addr, b"GET /nope HTTP/1.1\r\nHost: x\r\n\r\n").await;
    assert!(
        missing.starts_with("HTTP/1.1 404 Not Found\r\n"),
        "{missing}"
    );
    let root = http_answer(&addr, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").await;
    assert!(root.starts_with("HTTP/1.1 426 "), "{root}");
    let mut big = b"GET / HTTP/1.1\r\nHost: x\r\nX-Big: ".to_vec();
    big.extend(vec![b'a'; 20 << 10]);
    big.extend(b"\r\n\r\n");
    let large = http_answer(&addr, &big).await;
    assert!(
        large.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"),
        "{large}"
    );
    let mut many = b"GET / HTTP/1.1\r\nHost: x\r\n".to_vec();
    for i in 0..100 {
        many.extend(format!("X-{i}: y\r\n").as_bytes());
    }
    many.extend(b"\r\n");
    let many = http_answer(&addr, &many).await;
    assert!(many.starts_with("HTTP/1.1 431 "), "{many}");
    // Upgrades tungstenite would refuse without a status line.
    let key = "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    for (req, status) in [
        (format!("GET / HTTP/1.0\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n{key}Sec-WebSocket-Version: 13\r\n\r\n"), "400"),
        ("GET / HTTP/1.1\r\nUpgrade: websocket\r\n\r\n".to_string(), "400"),
        (format!("GET / HTTP/1.1\r\nUpgrade: h2c\r\nConnection: Upgrade\r\n{key}\r\n"), "400"),
        ("GET / HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\r\n".to_string(), "400"),
        (format!("GET / HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n{key}Sec-WebSocket-Version: 8\r\n\r\n"), "426"),
    ] {
        let got = http_answer(&addr, req.as_bytes()).await;
        assert!(got.starts_with(&format!("HTTP/1.1 {status} ")), "{req:?}: {got}");
    }
    let garbage = http_answer(
        &addr,
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03\r\n\r\n",
    )
    .await;
    assert!(garbage.starts_with("HTTP/1.1 400 "), "{garbage}");
    // The health check and the websocket still work.
    assert!(healthz(&addr).await.starts_with("HTTP/1.1 200 OK"));
    let mut c = PolicyClient::connect(&url).await.unwrap();
    c.infer(&example_observation(&KeyMap::libero(), &[0.5; 8], "x"))
        .await
        .unwrap();
}

/// A client's close frame is echoed (its code and reason), not answered by a bare EOF.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_close_frame_is_echoed() {
    use tokio_tungstenite::tungstenite::protocol::CloseFrame;
    let (url, _) = start(scripted(None).0, hardened(KeyChoice::Auto)).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let bye = CloseFrame {
        code: CloseCode::Normal,
        reason: "bye".into(),
    };
    c.socket().send(Message::Close(Some(bye))).await.unwrap();
    match tokio::time::timeout(Duration::from_secs(3), c.socket().next()).await {
        Ok(Some(Ok(Message::Close(Some(f))))) => {
            assert_eq!(f.code, CloseCode::Normal);
            assert_eq!(f.reason.as_str(), "bye");
        }
        other => panic!("expected the close echoed, got {other:?}"),
    }
}

/// A frame that breaks the websocket protocol is answered with close 1002 (1007 for text that is
/// not UTF-8), not a bare EOF.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_violations_close_with_1002() {
    let (url, _) = start(scripted(None).0, hardened(KeyChoice::Auto)).await;
    let cases: [(&[u8], CloseCode, &str); 4] = [
        // RSV1 set without an extension.
        (&[0xC2, 0x80, 0, 0, 0, 0], CloseCode::Protocol, "reserved"),
        // An unmasked frame from a client.
        (&[0x82, 0x01, 0x00], CloseCode::Protocol, "unmasked"),
        // Data opcode 3 is reserved.
        (
            &[0x83, 0x80, 0, 0, 0, 0],
            CloseCode::Protocol,
            "protocol violation",
        ),
        // A text frame of bytes that are not UTF-8 (mask 0: payload as is).
        (
            &[0x81, 0x82, 0, 0, 0, 0, 0xff, 0xfe],
            CloseCode::Invalid,
            "UTF-8",
        ),
    ];
    for (bytes, code, needle) in cases {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        raw(&mut c).write_all(bytes).await.unwrap();
        let reason = expect_close(&mut c, code, Duration::from_secs(3)).await;
        assert!(
            reason.to_lowercase().contains(&needle.to_lowercase()),
            "{bytes:x?}: {reason}"
        );
    }
}

/// `serve --rtc`: a client sending the last chunk's un-executed rows (`prev_chunk_left_over`,
/// un-normalised, with `inference_delay`) gets LeRobot's RTC chunk (the fixture's case 0,
/// `tools/make_lerobot_fixtures.py`); the metadata frame advertises the keys; malformed RTC keys
/// are error frames by name; a server without RTC refuses a leftover.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_rtc_guides_towards_the_clients_leftover() {
    use flashvla::model::rtc::{PrefixSchedule, RtcConfig};
    let dir = format!(
        "{}/tests/fixtures/lerobot/smolvla_tiny",
        env!("CARGO_MANIFEST_DIR")
    );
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
    let policy = Policy::load_cpu(&dir).unwrap();
    let cfg = policy.config().clone();
    let un = |z: &[f32]| -> Vec<f32> {
        z.iter()
            .enumerate()
            .map(|(i, &v)| cfg.action_norm.unnormalize(i % cfg.action_dim, v))
            .collect()
    };
    // Case 0 of rtc.safetensors: linear, max 10, horizon 4, delay 2.
    let rtc = read("rtc.safetensors");
    let (lshape, left) = f32s(&rtc, "case0.leftover");
    let (_, want) = f32s(&rtc, "case0.action.normalized");
    let (left, want) = (un(&left), un(&want));
    let inputs = read("inputs.safetensors");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&inputs).unwrap();
    let task = meta.metadata().as_ref().unwrap()["task"].clone();
    let (_, state) = f32s(&inputs, "observation.state");
    let (nshape, noise) = f32s(&inputs, "noise");
    let (ishape, img) = f32s(&inputs, "observation.images.top");
    let keys = KeyMap {
        name: "tiny".into(),
        state: vec!["state".into()],
        images: vec![flashvla::serve::keys::ImageKey {
            key: "cam_top".into(),
            camera: "top".into(),
        }],
        prompt: "prompt".into(),
        default_prompt: None,
        noise: "noise".into(),
    };
    let obs = |extra: Vec<(&str, Value)>| {
        let mut m = vec![
            ("state", msgpack::ndarray_f32(&[state.len()], &state)),
            ("prompt", Value::from(task.as_str())),
            ("noise", msgpack::ndarray_f32(&nshape, &noise)),
            ("cam_top", msgpack::ndarray_f32(&ishape, &img)),
        ];
        m.extend(extra);
        msgpack::map(m)
    };
    let rtc_keys = |shape: &[usize], left: &[f32], delay: Value| {
        vec![
            ("prev_chunk_left_over", msgpack::ndarray_f32(shape, left)),
            ("inference_delay", delay),
        ]
    };
    let mut opts = WorkerOptions::new(PolicySource::Dir(dir.clone().into()), Backend::Gpu);
    opts.rtc = Some(RtcConfig {
        prefix_attention_schedule: PrefixSchedule::Linear,
        max_guidance_weight: 10.0,
        execution_horizon: 4,
    });
    let worker = PolicyWorker::spawn(opts).unwrap();
    let (url, _) = start(worker, quiet(KeyChoice::Fixed(keys.clone()))).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    let r = field(&c.metadata, "rtc");
    assert_eq!(
        field(r, "prefix_attention_schedule").as_str(),
        Some("linear")
    );
    assert_eq!(field(r, "execution_horizon").as_u64(), Some(4));
    let r = c
        .infer(&obs(rtc_keys(&lshape, &left, Value::from(2))))
        .await
        .unwrap();
    let (_, got) = actions(&r);
    let err = got
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 1e-4,
        "served RTC chunk vs LeRobot: max abs err {err}"
    );
    // Without a leftover: the plain chunk (LeRobot's `action`).
    let r = c
        .infer(&obs(vec![("inference_delay", Value::from(2))]))
        .await
        .unwrap();
    let (_, got) = actions(&r);
    let (_, plain) = f32s(&read("outputs.safetensors"), "action");
    let err = got
        .iter()
        .zip(&plain)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(err <= 1e-4, "plain chunk: max abs err {err}");
    let bad: Vec<(Vec<(&str, Value)>, &str)> = vec![
        (
            rtc_keys(&[left.len()], &left, Value::from(2)),
            "expected [rows, 4]",
        ),
        (
            rtc_keys(&lshape, &left, Value::from(-1)),
            "`inference_delay` must be a non-negative integer",
        ),
        (
            vec![("prev_chunk_left_over", msgpack::ndarray_f32(&lshape, &left))],
            "needs `inference_delay`",
        ),
        (
            rtc_keys(&[7, 4], &[0.0; 28], Value::from(2)),
            "more than the chunk",
        ),
        (
            rtc_keys(&[1, 4], &[f32::NAN, 0.0, 0.0, 0.0], Value::from(0)),
            "not finite",
        ),
    ];
    for (extra, needle) in bad {
        let mut c = PolicyClient::connect(&url).await.unwrap();
        let e = c.infer(&obs(extra)).await.unwrap_err().to_string();
        assert!(e.contains(needle), "{needle}: {e}");
    }
    // A server without --rtc refuses a leftover by name.
    let plain_worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir.clone().into()),
        Backend::Gpu,
    ))
    .unwrap();
    let (url, _) = start(plain_worker, quiet(KeyChoice::Fixed(keys))).await;
    let mut c = PolicyClient::connect(&url).await.unwrap();
    assert!(get(c.metadata.as_map().unwrap(), "rtc").is_none());
    let e = c
        .infer(&obs(rtc_keys(&lshape, &left, Value::from(2))))
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("start serve with --rtc"), "{e}");
}
