//! `gallop eval --table` end to end: every row of the paper's layout is there for every
//! policy, a policy that stands still scores 0 everywhere, the same seed gives the same table,
//! shards merge into the unsharded table, one skill's rows alone score as in the whole
//! table, and the JSON, CSV, PNG and reference column are
//! written.
use crate::common;
use crate::common::gallop;
use gallop_learner::config::LearnerConfig;
use gallop_learner::export::{export_onnx, test_manifest};
use gallop_learner::ppo::{Ppo, default_device};
use std::path::Path;

fn table(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut c = gallop();
    c.args(["eval", "--table", "--robots", "4", "--config"])
        .arg(dir.join("t.toml"))
        .arg("--policy")
        .arg(dir.join("walk.onnx"))
        .arg("--policy")
        .arg(dir.join("stand.onnx"))
        .args(extra);
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "eval --table {extra:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn table_has_every_row_is_deterministic_and_shards_merge() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Two levels and a 2 s limit keep it quick.
    std::fs::write(
        d.join("t.toml"),
        format!(
            "extends = \"{}\"\n[table]\nlevels = 2\ntime_limit_s = 2.0\n",
            common::tiny_config().display()
        ),
    )
    .unwrap();
    let ppo = Ppo::new(LearnerConfig::default(), default_device());
    std::fs::write(d.join("walk.onnx"), export_onnx(&ppo.model, None, &test_manifest(vec![0])))
        .unwrap();
    std::fs::write(d.join("stand.onnx"), common::standing_onnx()).unwrap();
    std::fs::write(
        d.join("paper.toml"),
        "name = \"ref\"\n[[row]]\nskill = \"High Jump\"\ndirection = \"forward\"\nsuccess = 0.9\n",
    )
    .unwrap();
    let p = |f: &str| d.join(f).display().to_string();
    let out = table(
        d,
        &[
            "--json",
            &p("a.json"),
            "--csv",
            &p("a.csv"),
            "--plot",
            &p("a.png"),
            "--paper",
            &p("paper.toml"),
        ],
    );
    let text = String::from_utf8(out.stdout).unwrap();
    for row in [
        "High Jump",
        "Long Jump",
        "Stairs Traversal",
        "Crawl",
        "Blind Crawl",
        "Camera-offset Traversal",
    ] {
        assert!(text.contains(row), "{row} missing:\n{text}");
    }
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("a.json")).unwrap()).unwrap();
    let rows = rep["rows"].as_array().unwrap();
    let names: Vec<String> = rows
        .iter()
        .map(|r| format!("{}/{}", r["skill"].as_str().unwrap(), r["direction"].as_str().unwrap()))
        .collect();
    assert_eq!(
        names,
        [
            "High Jump/forward",
            "Long Jump/forward",
            "Stairs Traversal/forward",
            "Stairs Traversal/lateral",
            "Stairs Traversal/backward",
            "Crawl/forward",
            "Crawl/lateral",
            "Crawl/backward",
            "Blind Crawl/omnidirectional",
            "Camera-offset Traversal/forward"
        ]
    );
    for r in rows {
        let res = r["results"].as_array().unwrap();
        assert_eq!(res.len(), 2, "one result per policy");
        assert!(res.iter().all(|x| x["robots"] == 4), "{r}");
        // The standing policy (second column) never reaches a goal.
        assert_eq!(res[1]["success"].as_f64().unwrap(), 0.0, "standing still succeeded on {r}");
        assert!(res[1]["progress"].as_f64().unwrap() < 0.1, "standing still made progress on {r}");
    }
    assert_eq!(rows[0]["reference"].as_f64(), Some(0.9));
    let csv = std::fs::read_to_string(d.join("a.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        1 + 10 * 2 + 1,
        "header, a line per (row, policy), the reference line"
    );
    let png =
        png::Decoder::new(std::io::BufReader::new(std::fs::File::open(d.join("a.png")).unwrap()))
            .read_info()
            .unwrap();
    assert!(png.info().width > 500 && png.info().height > 200);

    // Same seed, same table; shards merged are the whole table.
    table(d, &["--json", &p("b.json")]);
    let strip = |f: &str| {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join(f)).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("reference");
        for r in v["rows"].as_array_mut().unwrap() {
            r.as_object_mut().unwrap().remove("reference");
        }
        v
    };
    assert_eq!(strip("a.json"), strip("b.json"), "same seed, same table");
    // One skill's rows alone score as they do in the whole table.
    table(d, &["--skill", "Crawl", "--json", &p("c.json")]);
    let (whole, crawl) = (strip("b.json"), strip("c.json"));
    let in_whole: Vec<_> = whole["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["skill"] == "Crawl")
        .cloned()
        .collect();
    assert_eq!(
        crawl["rows"].as_array().unwrap(),
        &in_whole,
        "--skill Crawl: its three rows, as in the whole table"
    );
    table(d, &["--shard", "0/3", "--out", &p("s0.json")]);
    table(d, &["--shard", "1/3", "--out", &p("s1.json")]);
    table(d, &["--shard", "2/3", "--out", &p("s2.json")]);
    let out = gallop()
        .args(["eval", "--config"])
        .arg(d.join("t.toml"))
        .args(["--merge", &p("s0.json"), &p("s1.json"), &p("s2.json"), "--json", &p("m.json")])
        .output()
        .unwrap();
    assert!(out.status.success(), "merge: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(strip("m.json"), strip("b.json"), "three shards merged equal the unsharded table");
    // A shard missing from the merge is no table: its rows show fewer robots.
    let out = gallop().args(["eval", "--merge", &p("s0.json"), &p("s0.json")]).output().unwrap();
    assert!(!out.status.success(), "the same shard twice must be refused");

    // A reference row that names no row is an error naming the file and the entry.
    std::fs::write(
        d.join("bad.toml"),
        "[[row]]\nskill = \"Backflip\"\ndirection = \"forward\"\nsuccess = 0.5\n",
    )
    .unwrap();
    let mut c = gallop();
    c.args(["eval", "--table", "--robots", "2", "--config"])
        .arg(d.join("t.toml"))
        .arg("--policy")
        .arg(d.join("stand.onnx"))
        .arg("--paper")
        .arg(d.join("bad.toml"));
    let out = c.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("bad.toml")
            && err.contains("row[0]")
            && err.contains("Backflip"),
        "{err}"
    );
}

/// A PS-Net snapshot runs the table through its depth camera (blind and raised for their
/// rows) and gets MOVE's collapse metric from its z_c output.
#[test]
fn psnet_snapshots_get_the_collapse_metric() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test/psnet_tiny.toml");
    let out = gallop()
        .args(["train", "--iterations", "1", "--config"])
        .arg(&cfg)
        .arg("--run-dir")
        .arg(d.join("run"))
        .output()
        .unwrap();
    assert!(out.status.success(), "train: {}", String::from_utf8_lossy(&out.stderr));
    std::fs::write(
        d.join("t.toml"),
        format!("extends = \"{}\"\n[table]\nlevels = 2\ntime_limit_s = 1.0\n", cfg.display()),
    )
    .unwrap();
    let out = gallop()
        .args(["eval", "--table", "--robots", "2", "--config"])
        .arg(d.join("t.toml"))
        .arg("--policy")
        .arg(d.join("run/snapshots/latest.onnx"))
        .arg("--json")
        .arg(d.join("t.json"))
        .output()
        .unwrap();
    assert!(out.status.success(), "eval --table: {}", String::from_utf8_lossy(&out.stderr));
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("t.json")).unwrap()).unwrap();
    for r in rep["rows"].as_array().unwrap() {
        let c = r["results"][0]["collapse"]
            .as_f64()
            .unwrap_or_else(|| panic!("no collapse metric: {r}"));
        assert!(c > 0.0 && c < 1.0, "{r}");
    }
}
