//! Every fuzz target's checked-in corpus (`fuzz/corpus/<target>/`: seeds, what libFuzzer
//! kept, and every crash it found, as a regression input) through the same harness function
//! the target calls (`gallop::fuzz`), so a plain `cargo test` covers them.
use std::path::{Path, PathBuf};

fn corpus(target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
}

#[test]
fn every_corpus_input_passes_its_harness() {
    for (target, harness) in gallop::fuzz::TARGETS {
        let files = corpus(target);
        assert!(files.len() >= 2, "{target}: a corpus of {} files", files.len());
        for f in &files {
            let data = std::fs::read(f).unwrap();
            let caught = std::panic::catch_unwind(|| harness(&data));
            assert!(caught.is_ok(), "{target}: {} breaks its harness", f.display());
        }
        eprintln!("{target}: {} inputs", files.len());
    }
}

/// Writes the seed inputs (run once by hand: `cargo test --release --test fuzz_corpus --
/// --ignored`); libFuzzer grows the corpus from them.
#[test]
#[ignore]
fn write_seeds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let put = |target: &str, name: &str, bytes: &[u8]| {
        std::fs::create_dir_all(root.join(target)).unwrap();
        std::fs::write(root.join(target).join(name), bytes).unwrap();
    };
    let c = gallop::fuzz::zero_chunk(2, 1);
    put("chunk", "valid-protobuf", &[&[0u8][..], &prost::Message::encode_to_vec(&c)].concat());
    put("chunk", "structured", &(0..64u8).map(|i| i.wrapping_mul(37) | 1).collect::<Vec<_>>());
    put("snapshot", "signed-standing", &[&[0u8][..], gallop::fuzz::standing_onnx()].concat());
    put("snapshot", "unsigned-standing", &[&[1u8][..], gallop::fuzz::standing_onnx()].concat());
    put("udp", "ramp", &(0..255u8).collect::<Vec<_>>());
    put("udp", "steady", &[3u8, 2].repeat(120));
    for f in ["configs/test/tiny.toml", "configs/train/flat.toml", "configs/cluster/secure.toml"] {
        let text = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(f)).unwrap();
        put("config", &f.replace('/', "_"), &text);
    }
    let dir = tempfile::tempdir().unwrap();
    let mut r = gallop_broker::registry::Registry::open(dir.path()).unwrap();
    for k in 0..3u8 {
        r.publish(&gallop_proto::pb::PolicySnapshot {
            onnx: vec![k],
            iteration: k as u64,
            ..Default::default()
        })
        .unwrap();
    }
    r.set_tag("stable", 2).unwrap();
    r.promote(gallop_proto::pb::Promotion {
        version: 1,
        metric: "seed".into(),
        score: 0.5,
        by: "admin".into(),
        ..Default::default()
    })
    .unwrap();
    put("registry", "three-versions", &std::fs::read(dir.path().join("index.json")).unwrap());
    put("registry", "empty", b"{\"versions\":[],\"tags\":{}}");
}
