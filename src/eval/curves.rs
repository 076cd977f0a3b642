//! `gallop plot-run RUN`: a run's curriculum levels and tracked success over its iterations,
//! from `metrics.jsonl` (and `config.toml` for the tracking term's maximum), as a PNG.
use super::chart::{Series, line_chart};
use crate::config::GallopConfig;
use anyhow::{Context, Result, ensure};
use std::collections::BTreeMap;
use std::path::Path;

/// Mean of the last `k` values at each point (the curves of a noisy log).
fn running_mean(v: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    (0..v.len())
        .map(|i| {
            let from = (i + 1).saturating_sub(k);
            (v[i].0, v[from..=i].iter().map(|p| p.1).sum::<f64>() / (i + 1 - from) as f64)
        })
        .collect()
}

/// Writes `out` from the run folder `run`; returns the panels' series count.
pub fn plot_run(run: &Path, out: &Path) -> Result<usize> {
    let cfg = GallopConfig::load(Some(&run.join("config.toml")))?;
    let text = std::fs::read_to_string(run.join("metrics.jsonl"))
        .with_context(|| format!("read {}", run.join("metrics.jsonl").display()))?;
    let mut levels: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let (mut tracking, mut passed) = (Vec::new(), Vec::new());
    for (n, line) in text.lines().enumerate() {
        let m: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}: line {}", run.join("metrics.jsonl").display(), n + 1))?;
        let it = m["iteration"].as_f64().unwrap_or(n as f64 + 1.0);
        let reward: BTreeMap<String, f64> = m["reward"]
            .as_object()
            .map(|o| o.iter().filter_map(|(k, v)| v.as_f64().map(|x| (k.clone(), x))).collect())
            .unwrap_or_default();
        tracking.push((it, crate::wiring::tracking_fraction(&cfg, &reward)));
        if let Some(o) = m["terrain_level"].as_object() {
            for (k, v) in o {
                levels.entry(k.clone()).or_default().push((it, v.as_f64().unwrap_or(0.0)));
            }
        }
        let episodes = m["episodes"].as_f64().unwrap_or(0.0);
        if episodes > 0.0 && m["terrain_level"].is_object() {
            passed.push((it, m["curriculum"]["promoted"].as_f64().unwrap_or(0.0) / episodes));
        }
    }
    ensure!(!tracking.is_empty(), "{}: no iterations logged", run.display());
    let smooth = 10;
    let mut success = vec![Series {
        name: "velocity tracking (of max)".into(),
        points: running_mean(&tracking, smooth),
    }];
    if !passed.is_empty() {
        success.push(Series {
            name: "tiles passed per episode".into(),
            points: running_mean(&passed, smooth),
        });
    }
    let mut panels =
        vec![("tracked success (10-iteration means)".to_string(), [0.0, 1.0], success)];
    if !levels.is_empty() {
        let top = cfg.env.terrain.num_levels.saturating_sub(1).max(1) as f64;
        let lines = levels
            .into_iter()
            .map(|(k, v)| Series { name: k, points: running_mean(&v, smooth) })
            .collect();
        panels.push(("curriculum: mean terrain level".to_string(), [0.0, top], lines));
    }
    let count = panels.iter().map(|p| p.2.len()).sum();
    let title = format!(
        "{} - {} iterations",
        run.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
        tracking.len()
    );
    line_chart(out, &title, "iteration", &panels)
        .with_context(|| format!("write {}", out.display()))?;
    Ok(count)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_folder_becomes_a_png_with_its_curves() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = GallopConfig {
            env: gallop_sim::env::EnvConfig {
                terrain: gallop_sim::terrain::TerrainConfig { enabled: true, ..Default::default() },
                ..Default::default()
            },
            ..Default::default()
        };
        std::fs::write(dir.path().join("config.toml"), cfg.to_toml()).unwrap();
        let lines: Vec<String> = (1..=30)
            .map(|i| format!(r#"{{"iteration":{i},"episodes":4,"reward":{{"tracking_lin_vel":{}}},"terrain_level":{{"stairs_up":{},"gap":1.0}},"curriculum":{{"promoted":{}}}}}"#, 0.01 * i as f64 / 30.0, i as f64 / 10.0, i % 3))
            .collect();
        std::fs::write(dir.path().join("metrics.jsonl"), lines.join("\n")).unwrap();
        let out = dir.path().join("curves.png");
        assert_eq!(
            plot_run(dir.path(), &out).unwrap(),
            4,
            "tracking, tiles passed, two terrain types"
        );
        let png = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()))
            .read_info()
            .unwrap();
        assert!(png.info().width > 600);
        // A run with no log says which folder.
        std::fs::write(dir.path().join("metrics.jsonl"), "").unwrap();
        let e = plot_run(dir.path(), &out).unwrap_err().to_string();
        assert!(e.contains("no iterations"), "{e}");
    }
}
