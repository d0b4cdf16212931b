//! The files flashvla writes and reads (issue 26): an output never replaces a FIFO, a socket or a
//! directory, nor follows a link planted at a temporary name; a file a checkpoint or a flag names
//! must be a regular file (a FIFO must not block, a huge file must not grow the process), is read
//! under its kind's limit, and a checkpoint's paths stay inside the checkpoint.
#![cfg(unix)]

use flashvla::fsio::{self, Kind};
use flashvla::predict::{predict, PredictArgs};
use flashvla::weights::Checkpoint;
use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

const DEMO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
const SMOLVLA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/lerobot/smolvla_tiny"
);

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flashvla-files-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap();
    assert_eq!(
        unsafe { libc::mkfifo(c.as_ptr(), 0o600) },
        0,
        "mkfifo {p:?}"
    );
}

/// The error of a call that must fail.
fn refused<T>(r: flashvla::Result<T>, what: &str) -> String {
    match r {
        Ok(_) => panic!("{what} succeeded"),
        Err(e) => e.to_string(),
    }
}

fn is_fifo(p: &Path) -> bool {
    std::fs::symlink_metadata(p)
        .map(|m| m.file_type().is_fifo())
        .unwrap_or(false)
}

/// `f`'s result, or a failure if it has not returned in 60 s: a read that blocks on a FIFO is
/// the defect, and must fail the test rather than hang it.
fn within_a_minute<T: Send + 'static>(what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("{what}: still blocked after 60 s"))
}

/// A real copy of a fixture directory (the checks here look at where files really are).
fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap().flatten() {
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

fn smolvla_copy(tag: &str) -> PathBuf {
    let d = tmp(tag).join("ckpt");
    copy_dir(Path::new(SMOLVLA), &d);
    d
}

fn open_err(dir: &Path) -> String {
    let dir = dir.to_path_buf();
    within_a_minute("Checkpoint::open", move || match Checkpoint::open(&dir) {
        Ok(_) => panic!("{dir:?} opened"),
        Err(e) => e.to_string(),
    })
}

/// `policy_preprocessor.json` with the normaliser's `state_file` set to `name`.
fn set_state_file(dir: &Path, name: &str) {
    let p = dir.join("policy_preprocessor.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let step = v["steps"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|s| s["registry_name"] == "normalizer_processor")
        .unwrap();
    step["state_file"] = name.into();
    std::fs::write(&p, v.to_string()).unwrap();
}

fn inputs_file(path: &Path) {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let state: Vec<u8> = [0.1f32; 8].iter().flat_map(|x| x.to_le_bytes()).collect();
    let toks: Vec<u8> = [5i64, 17, 42]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let views = vec![
        (
            "observation.state".to_string(),
            TensorView::new(Dtype::F32, vec![8], &state).unwrap(),
        ),
        (
            "observation.language.tokens".to_string(),
            TensorView::new(Dtype::I64, vec![3], &toks).unwrap(),
        ),
    ];
    safetensors::serialize_to_file(views, None, path).unwrap();
}

fn predict_to(inputs: &Path, out: &Path) -> flashvla::Result<()> {
    predict(
        None,
        &PredictArgs::new(DEMO.into(), inputs.into(), out.into()),
    )
    .map(|_| ())
}

fn actions_in(bytes: &[u8]) -> usize {
    let st = safetensors::SafeTensors::deserialize(bytes).expect("safetensors output");
    st.tensor("action").unwrap().data().len() / 4
}

#[test]
fn predict_out_onto_a_fifo_writes_into_it_and_leaves_it_a_fifo() {
    let d = tmp("fifo-out");
    let inputs = d.join("in.safetensors");
    inputs_file(&inputs);
    let fifo = d.join("out.fifo");
    mkfifo(&fifo);
    let reader = {
        let fifo = fifo.clone();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(std::fs::read(&fifo));
        });
        rx
    };
    let r = predict_to(&inputs, &fifo);
    // Let a reader still waiting (predict failed before opening the FIFO) see EOF.
    {
        use std::os::unix::fs::OpenOptionsExt;
        let _ = std::fs::OpenOptions::new()
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(&fifo);
    }
    r.unwrap();
    let got = reader
        .recv_timeout(Duration::from_secs(60))
        .expect("the FIFO's reader got its bytes")
        .unwrap();
    assert!(
        is_fifo(&fifo),
        "--out replaced the FIFO with a regular file"
    );
    assert!(actions_in(&got) > 0);
    // Nothing was left beside it.
    let names: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn predict_out_follows_no_link_planted_at_a_temporary_name() {
    let d = tmp("planted");
    let inputs = d.join("in.safetensors");
    inputs_file(&inputs);
    let out = d.join("out.safetensors");
    std::fs::write(&out, b"old output").unwrap();
    let victim = d.join("victim");
    std::fs::write(&victim, b"precious").unwrap();
    // The name the old writer used (OUT.<pid>.tmp), and a few more a guesser might try.
    for n in [
        format!("out.safetensors.{}.tmp", std::process::id()),
        "out.safetensors.tmp".into(),
        ".out.safetensors.tmp".into(),
    ] {
        std::os::unix::fs::symlink(&victim, d.join(n)).unwrap();
    }
    predict_to(&inputs, &out).unwrap();
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    let m = std::fs::symlink_metadata(&out).unwrap();
    assert!(m.file_type().is_file(), "{m:?}");
    assert!(actions_in(&std::fs::read(&out).unwrap()) > 0);
    // No temporary file left behind: the inputs, out, the victim and the three links.
    assert_eq!(std::fs::read_dir(&d).unwrap().count(), 6);
}

#[test]
fn writes_keep_a_link_and_refuse_sockets_directories_and_dangling_links() {
    let d = tmp("write");
    // A link to a regular file: the file gets the bytes, the link stays.
    let real = d.join("real");
    std::fs::write(&real, b"old").unwrap();
    let link = d.join("link");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    fsio::write_file(&link, b"new").unwrap();
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(std::fs::read(&real).unwrap(), b"new");
    // A socket is neither written nor replaced.
    let sock = d.join("sock");
    let _listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
    let e = fsio::write_file(&sock, b"x").unwrap_err().to_string();
    assert!(e.contains("a socket") && e.contains("sock"), "{e}");
    assert!(std::fs::symlink_metadata(&sock)
        .unwrap()
        .file_type()
        .is_socket());
    // Nor a directory.
    let e = fsio::write_file(&d, b"x").unwrap_err().to_string();
    assert!(e.contains("a directory"), "{e}");
    // A link to nothing would be replaced by a regular file: refused, the link kept.
    let dangling = d.join("dangling");
    std::os::unix::fs::symlink(d.join("nowhere"), &dangling).unwrap();
    let e = fsio::write_file(&dangling, b"x").unwrap_err().to_string();
    assert!(e.contains("link to nothing"), "{e}");
    assert!(!d.join("nowhere").exists());
    // A replaced file keeps its permissions.
    use std::os::unix::fs::PermissionsExt;
    let private = d.join("private");
    std::fs::write(&private, b"old").unwrap();
    std::fs::set_permissions(&private, std::fs::Permissions::from_mode(0o600)).unwrap();
    fsio::write_file(&private, b"new").unwrap();
    let m = std::fs::metadata(&private).unwrap();
    assert_eq!(m.permissions().mode() & 0o777, 0o600);
    assert_eq!(std::fs::read(&private).unwrap(), b"new");
    // A new file appears whole.
    fsio::write_file(&d.join("new"), b"fresh").unwrap();
    assert_eq!(std::fs::read(d.join("new")).unwrap(), b"fresh");
}

#[test]
fn a_state_file_that_is_a_fifo_or_huge_fails_naming_the_file_and_the_limit() {
    let dir = smolvla_copy("state-fifo");
    mkfifo(&dir.join("stats.fifo"));
    set_state_file(&dir, "stats.fifo");
    let e = open_err(&dir);
    assert!(e.contains("stats.fifo") && e.contains("a FIFO"), "{e}");

    // 1 GiB of holes: refused from its size, never read.
    let dir = smolvla_copy("state-huge");
    let f = std::fs::File::create(dir.join("huge.safetensors")).unwrap();
    f.set_len(1 << 30).unwrap();
    set_state_file(&dir, "huge.safetensors");
    let e = open_err(&dir);
    let limit = Kind::StateFile.limit();
    assert!(
        e.contains("huge.safetensors") && e.contains(&format!("{limit}-byte limit")),
        "{e}"
    );
}

#[test]
fn checkpoint_paths_that_leave_the_checkpoint_are_refused() {
    let dir = smolvla_copy("escape");
    let stats = "policy_preprocessor_step_5_normalizer_processor.safetensors";
    std::fs::copy(dir.join(stats), dir.parent().unwrap().join(stats)).unwrap();
    // Even an absolute path to the checkpoint's own file: a checkpoint names files inside it.
    let absolute = dir.join(stats).display().to_string();
    for name in [
        format!("../{stats}"),
        absolute,
        format!("tiny_smolvlm/../../{stats}"),
    ] {
        set_state_file(&dir, &name);
        let e = open_err(&dir);
        assert!(
            e.contains("must name a file inside the checkpoint"),
            "{name}: {e}"
        );
    }
    // A directory link out of the checkpoint.
    std::os::unix::fs::symlink(dir.parent().unwrap(), dir.join("out")).unwrap();
    set_state_file(&dir, &format!("out/{stats}"));
    let e = open_err(&dir);
    assert!(e.contains("directory link"), "{e}");
    set_state_file(&dir, stats);
    Checkpoint::open(&dir).unwrap();
    // vlm_model_name (the VLM's config and tokenizer directory) too.
    let cfg = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    v["vlm_model_name"] = "../tiny_smolvlm".into();
    std::fs::write(&cfg, v.to_string()).unwrap();
    let e = open_err(&dir);
    assert!(
        e.contains("vlm_model_name") && e.contains("inside the checkpoint"),
        "{e}"
    );
}

#[test]
fn a_fifo_in_place_of_a_checkpoint_file_fails_instead_of_blocking() {
    for file in [
        "config.json",
        "model.safetensors",
        "policy_postprocessor.json",
        // Optional: a FIFO there is refused, not taken for "no flashvla.json".
        "flashvla.json",
    ] {
        let dir = smolvla_copy(&format!("fifo-{file}"));
        let _ = std::fs::remove_file(dir.join(file));
        mkfifo(&dir.join(file));
        let e = open_err(&dir);
        assert!(e.contains(file) && e.contains("a FIFO"), "{file}: {e}");
    }
    // The tokenizer, read when the preprocessor is built.
    let dir = smolvla_copy("fifo-tokenizer");
    let tok = dir.join("tiny_smolvlm/tokenizer.json");
    std::fs::remove_file(&tok).unwrap();
    mkfifo(&tok);
    let e = within_a_minute("the preprocessor", move || {
        let p = flashvla::Policy::load_cpu(&dir).unwrap();
        refused(p.preprocessor(None), "a FIFO tokenizer")
    });
    assert!(e.contains("tokenizer.json") && e.contains("a FIFO"), "{e}");
}

#[test]
fn files_flags_name_must_be_regular_and_small() {
    let d = tmp("flags");
    let fifo = d.join("fifo");
    mkfifo(&fifo);
    let big = d.join("big.json");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(Kind::Bounds.limit() + 1)
        .unwrap();
    // --action-bounds
    for (p, needle) in [
        (fifo.clone(), "a FIFO".to_string()),
        (big.clone(), format!("{}-byte limit", Kind::Bounds.limit())),
    ] {
        let e = within_a_minute("--action-bounds", move || {
            refused(flashvla::guard::ActionBounds::from_json_file(&p), "bounds")
        });
        assert!(e.contains(&needle), "{e}");
    }
    // --keys
    #[cfg(feature = "serve")]
    for (p, needle) in [
        (fifo.clone(), "a FIFO".to_string()),
        (big.clone(), format!("{}-byte limit", Kind::KeyMap.limit())),
    ] {
        let e = within_a_minute("--keys", move || {
            refused(
                flashvla::serve::keys::KeyChoice::parse(p.to_str().unwrap()),
                "keys",
            )
        });
        assert!(
            e.contains(&needle) && e.contains(d.to_str().unwrap()),
            "{e}"
        );
    }
    // predict --inputs
    let out = d.join("out.safetensors");
    let e = within_a_minute("--inputs", move || {
        refused(predict_to(&fifo, &out), "inputs")
    });
    assert!(e.contains("a FIFO"), "{e}");
}

/// A folder the LeRobot plugin saves while fine-tuning (`type: flashvla`, `init` naming the
/// checkpoint beside it) opens that checkpoint; a name leading out, one naming another plugin
/// folder, or none at all is refused with the reason.
#[test]
fn a_plugin_folder_opens_the_checkpoint_its_init_names_and_no_other() {
    let root = tmp("plugin");
    let folder = root.join("pretrained_model");
    copy_dir(Path::new(SMOLVLA), &folder.join("flashvla_checkpoint"));
    let write =
        |v: serde_json::Value| std::fs::write(folder.join("config.json"), v.to_string()).unwrap();
    write(
        serde_json::json!({"type": "flashvla", "init": "flashvla_checkpoint", "checkpoint": null}),
    );
    let direct = Checkpoint::open(folder.join("flashvla_checkpoint")).unwrap();
    let followed = Checkpoint::open(&folder).unwrap();
    assert_eq!(followed.dir, folder.join("flashvla_checkpoint"));
    assert_eq!(
        format!("{:?}", followed.config),
        format!("{:?}", direct.config)
    );
    // `checkpoint` where `init` is unset (the plugin's inference config).
    write(serde_json::json!({"type": "flashvla", "checkpoint": "flashvla_checkpoint"}));
    assert_eq!(
        Checkpoint::open(&folder).unwrap().dir,
        folder.join("flashvla_checkpoint")
    );
    let absolute = folder.join("flashvla_checkpoint").display().to_string();
    for name in ["../pretrained_model/flashvla_checkpoint", absolute.as_str()] {
        write(serde_json::json!({"type": "flashvla", "init": name}));
        let e = open_err(&folder);
        assert!(e.contains("not a folder inside this one"), "{name}: {e}");
    }
    write(serde_json::json!({"type": "flashvla"}));
    assert!(open_err(&folder).contains("neither `init` nor `checkpoint`"));
    // A plugin folder naming a plugin folder.
    let outer = root.join("outer");
    std::fs::create_dir_all(&outer).unwrap();
    std::fs::rename(&folder, outer.join("inner")).unwrap();
    let inner = outer.join("inner");
    std::fs::write(
        inner.join("config.json"),
        serde_json::json!({"type": "flashvla", "init": "flashvla_checkpoint"}).to_string(),
    )
    .unwrap();
    std::fs::write(
        outer.join("config.json"),
        serde_json::json!({"type": "flashvla", "init": "inner"}).to_string(),
    )
    .unwrap();
    assert!(open_err(&outer).contains("names another plugin folder"));
    let _ = std::fs::remove_dir_all(&root);
}
