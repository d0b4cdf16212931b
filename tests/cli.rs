//! The `flashvla` binary itself: every numeric flag has a range (the flags that used to panic or
//! abort are refused with a usage error instead), `run` names the backend it really used, the
//! demo is found at run time next to the executable and never under a world-writable directory,
//! and `run --async` on a policy that emits NaN executes finite holds and counts the errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const EXE: &str = env!("CARGO_BIN_EXE_flashvla");
const DEMO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");

fn flashvla(args: &[&str]) -> Output {
    Command::new(EXE)
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .env("FLASHVLA_TUNE", "off")
        .output()
        .expect("the flashvla binary runs")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A usage error (exit 2) whose message says what is wrong, never a panic or an abort.
fn refused(args: &[&str], needle: &str) {
    let o = flashvla(args);
    let (_, err) = text(&o);
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(err.contains(needle), "{args:?}: {err}");
}

#[test]
fn numeric_flags_out_of_range_are_usage_errors_not_panics() {
    refused(&["run", "--ticks", "1000000000000"], "outside 1..=10000000");
    refused(&["run", "--ticks", "0"], "outside 1..=10000000");
    refused(
        &["run", "--async", "--hz", "1e-20"],
        "outside [0.01, 10000]",
    );
    refused(&["run", "--async", "--hz", "NaN"], "outside [0.01, 10000]");
    refused(
        &["run", "--async", "--extra-latency-ms", "inf"],
        "outside [0, 60000]",
    );
    refused(&["run", "--async", "--delay=-1"], "not a whole number");
    refused(&["run", "--action-margin=-1"], "outside [0, 100]");
    refused(&["bench-serve", "--requests", "0"], "outside 1..=10000000");
    refused(&["bench", "--reps", "0"], "outside 1..=10000");
    refused(
        &["serve", "--max-message-mb", "18446744073709551615"],
        "outside 1..=4096",
    );
    refused(
        &["serve", "--idle-timeout-s", "0"],
        "outside [0.001, 86400]",
    );
    refused(&["serve", "--max-connections", "0"], "outside 1..=4096");
    refused(
        &[
            "predict",
            "--checkpoint",
            DEMO,
            "--inputs",
            "x",
            "--out",
            "y",
            "--ticks",
            "18446744073709551615",
        ],
        "outside 1..=100000",
    );
}

#[test]
fn run_names_the_backend_it_used() {
    for (backend, want) in [("cpu", "backend cpu (cpu twins)"), ("gpu", "backend gpu (")] {
        let o = flashvla(&["run", "--ticks", "1", "--backend", backend]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{err}");
        assert!(out.contains(want), "{backend}: {out}");
    }
}

/// `flashvla` with every GPU driver hidden from the loaders (Vulkan ICDs, EGL vendors): as on a
/// machine with only a Rust toolchain.
fn without_gpu_drivers(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(EXE);
    c.args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/egl.json")
        .env("FLASHVLA_TUNE", "off")
        .env_remove("FLASHVLA_BACKEND")
        .env_remove("FLASHVLA_ADAPTER");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("the flashvla binary runs")
}

/// The README's first command on a machine without any GPU driver streams the demo on the CPU
/// twins and says so in one line; asking for the GPU there is the clear no-adapter error.
#[test]
fn without_a_gpu_driver_run_falls_back_to_the_cpu_twins_and_says_so() {
    let (out, err) = text(&without_gpu_drivers(&["info"], &[]));
    assert!(
        !out.contains("backend Vulkan") && !out.contains("backend Gl"),
        "the loaders still found an adapter, so this test proves nothing: {out}"
    );
    let o = without_gpu_drivers(&["run", "--ticks", "4"], &[]);
    let (out, err2) = text(&o);
    assert!(o.status.success(), "{err}{err2}");
    assert!(out.contains("backend cpu (cpu twins)"), "{out}");
    assert!(out.contains("tick    3 steady"), "{out}");
    let notices: Vec<_> = err2.lines().filter(|l| l.contains("CPU twins")).collect();
    assert_eq!(notices.len(), 1, "one notice: {err2}");
    assert!(notices[0].contains("no GPU adapter found"), "{err2}");
    for (args, env) in [
        (&["run", "--ticks", "1", "--backend", "gpu"][..], &[][..]),
        (
            &["run", "--ticks", "1"][..],
            &[("FLASHVLA_BACKEND", "vulkan")][..],
        ),
    ] {
        let o = without_gpu_drivers(args, env);
        let (_, err) = text(&o);
        assert!(!err.contains("panicked"), "{args:?} {env:?}: {err}");
        assert_eq!(o.status.code(), Some(1), "{args:?} {env:?}: {err}");
        assert!(err.contains("no adapter"), "{args:?} {env:?}: {err}");
    }
}

/// A copy of the binary with nothing around it finds no demo; one under a world-writable
/// directory (a planted `weights/demo` in /tmp) refuses it; the real one finds the shipped demo
/// without any build-time path.
#[test]
fn the_demo_is_found_at_run_time_and_never_under_a_world_writable_directory() {
    use std::os::unix::fs::PermissionsExt;
    let base = std::env::temp_dir().join(format!("flashvla-cli-demo-{}", std::process::id()));
    let planted = base.join("weights/demo");
    std::fs::create_dir_all(&planted).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(Path::new(DEMO).join(f), planted.join(f)).unwrap();
    }
    std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o777)).unwrap();
    let exe: PathBuf = base.join("flashvla");
    std::fs::copy(EXE, &exe).unwrap();
    let o = Command::new(&exe)
        .args(["run", "--ticks", "1", "--backend", "cpu"])
        .env_remove("CARGO_MANIFEST_DIR")
        .output()
        .unwrap();
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("no demo checkpoint found"), "{err}");
    assert!(err.contains("under world-writable"), "{err}");
    // Our own 0700 directory under a sticky /tmp (a `mktemp -d` clone) is nobody else's to plant in.
    let own = std::env::temp_dir().join(format!("flashvla-cli-own-{}", std::process::id()));
    std::fs::create_dir_all(own.join("weights/demo")).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(Path::new(DEMO).join(f), own.join("weights/demo").join(f)).unwrap();
    }
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::fs::copy(EXE, own.join("flashvla")).unwrap();
    let o = Command::new(own.join("flashvla"))
        .args(["run", "--ticks", "1", "--backend", "cpu"])
        .env_remove("CARGO_MANIFEST_DIR")
        .output()
        .unwrap();
    let (_, err) = text(&o);
    std::fs::remove_dir_all(&own).unwrap();
    let tmp = std::fs::metadata(std::env::temp_dir())
        .unwrap()
        .permissions()
        .mode();
    let plantable = tmp & 0o002 != 0 && tmp & 0o1000 == 0;
    assert_eq!(o.status.success(), !plantable, "{err}");
    // The built binary sits under target/: found by walking up from the executable.
    let o = Command::new(EXE)
        .args(["run", "--ticks", "1", "--backend", "cpu"])
        .env_remove("CARGO_MANIFEST_DIR")
        .current_dir("/")
        .output()
        .unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .canonicalize()
        .unwrap();
    assert!(
        out.contains(&format!("{}", root.join("weights/demo").display())),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// `run --async` on a policy whose output overflows: every executed action is finite, the
/// failed steps are labelled `fault` (not `policy`), and the errors are counted.
#[test]
fn run_async_on_a_poisoned_policy_holds_finite_actions_and_counts_the_errors() {
    use flashvla::weights::{schema, write_checkpoint, Checkpoint};
    let ck = Checkpoint::open(DEMO).unwrap();
    let mut tensors = std::collections::BTreeMap::new();
    for (name, shape) in schema(&ck.config) {
        let mut v = ck.f32(&name).unwrap();
        if name == "action_out_proj.bias" {
            v[0] = 3e38;
        }
        tensors.insert(name, (shape, v));
    }
    let dir = std::env::temp_dir().join(format!("flashvla-cli-poison-{}", std::process::id()));
    write_checkpoint(&dir, &ck.config, &tensors, flashvla::DType::F32).unwrap();
    let o = flashvla(&[
        "run",
        "--async",
        "--model",
        dir.to_str().unwrap(),
        "--ticks",
        "40",
        "--hz",
        "200",
        "--horizon",
        "5",
        "--backend",
        "cpu",
        "--json",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let mut policy_steps = 0;
    let mut fault_steps = 0;
    for line in out.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if let Some(a) = v.get("action") {
            // serde_json writes NaN as null: every value must be a finite number.
            for x in a.as_array().unwrap() {
                assert!(x.as_f64().is_some_and(f64::is_finite), "{line}");
            }
            match v["source"].as_str().unwrap() {
                "policy" => policy_steps += 1,
                "fault" => fault_steps += 1,
                _ => {}
            }
        } else {
            let c = &v["summary"]["control"];
            assert!(c["errors"].as_u64().unwrap() > 0, "{line}");
            assert_eq!(c["faults"].as_u64().unwrap(), fault_steps, "{line}");
        }
    }
    assert_eq!(
        policy_steps, 0,
        "no step may execute the poisoned policy's chunk"
    );
    assert!(fault_steps > 0);
    assert!(err.contains("unsafe actions withheld"), "{err}");
}

/// With a low fd limit, 150 idle sockets used to starve `accept` and so `/healthz` (the
/// handshake timeout here is a minute: only the server's own defence can save it). Out of file
/// descriptors, the server now closes its oldest pending socket and accepts again.
#[test]
fn serve_answers_healthz_under_a_low_fd_limit_with_150_idle_sockets() {
    use std::io::{BufRead, BufReader, Read, Write};
    use std::net::TcpStream;
    let mut server = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -n 40 && exec {EXE} serve --port 0 --backend cpu --handshake-timeout-s 60"
        ))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(server.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on ws://")
        .unwrap_or_else(|| panic!("{line:?}"))
        .to_string();
    let idle: Vec<TcpStream> = (0..150)
        .map(|_| TcpStream::connect(&addr).unwrap())
        .collect();
    std::thread::sleep(std::time::Duration::from_millis(200));
    let t = std::time::Instant::now();
    let mut h = TcpStream::connect(&addr).unwrap();
    h.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut body = String::new();
    let r = h.read_to_string(&mut body);
    let _ = server.kill();
    let _ = server.wait();
    drop(idle);
    assert!(r.is_ok(), "{r:?}");
    assert!(body.starts_with("HTTP/1.1 200 OK"), "{body:?}");
    assert!(
        t.elapsed() < std::time::Duration::from_secs(5),
        "{:?}",
        t.elapsed()
    );
}

/// `bench --profile` on the demo prints each pass's dispatches by family and by stage with the
/// sum-vs-wall gap; on the CPU twins it is refused with a message, not a panic.
#[test]
fn bench_profile_prints_the_tables_and_refuses_the_cpu_twins() {
    let o = flashvla(&["bench", "--profile", "--reps", "1"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    for want in [
        "timing: ",
        "FMA probe peak (this run)",
        "#### prefill:",
        "#### tick:",
        "wall − sum",
        "| family | dispatches |",
        "| stage | dispatches |",
        "| expert.0 |",
        "| flow |",
    ] {
        assert!(out.contains(want), "{want:?} missing from:\n{out}");
    }
    let o = flashvla(&["bench", "--profile", "--backend", "cpu"]);
    let (_, err) = text(&o);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("CPU twins"), "{err}");
}

/// `serve`'s files (`--token-file`, `--keys`) must be regular files under a size limit: a FIFO
/// used to block it forever, `/dev/zero` to grow it without bound (issue 26). Both are refused,
/// naming the flag, before the policy even loads.
#[cfg(unix)]
#[test]
fn serve_refuses_a_fifo_or_a_huge_file_as_its_token_or_key_map() {
    let d = std::env::temp_dir().join(format!("flashvla-cli-files-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let fifo = d.join("fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let huge = d.join("huge");
    std::fs::File::create(&huge)
        .unwrap()
        .set_len(1 << 30)
        .unwrap();
    let (fifo, huge) = (fifo.to_str().unwrap(), huge.to_str().unwrap());
    for (args, needles) in [
        (["--token-file", fifo], ["--token-file", "a FIFO"]),
        (["--token-file", huge], ["--token-file", "byte limit"]),
        (["--keys", fifo], ["--keys", "a FIFO"]),
    ] {
        let mut child = Command::new(EXE)
            .args(["serve", "--port", "0"])
            .args(args)
            .env("XDG_RUNTIME_DIR", std::env::temp_dir())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t.elapsed() > std::time::Duration::from_secs(60) {
                let _ = child.kill();
                panic!("serve {args:?} still running after 60 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let o = child.wait_with_output().unwrap();
        let (_, err) = text(&o);
        assert!(!o.status.success(), "{args:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{args:?}: {err}");
        }
    }
    let _ = std::fs::remove_dir_all(&d);
}
