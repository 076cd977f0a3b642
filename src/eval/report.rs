//! Table I's report: each row's summary per policy (success, the harder half, progress,
//! the collapse metric), the reference column (`--paper FILE`), and the report as the
//! terminal's text, JSON and CSV.
use super::table::{Cell, TableRun, ZcMoments, all_rows, rows};
use crate::config::TableConfig;
use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One row's numbers for one policy.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Robots counted (all levels present).
    pub robots: u32,
    /// Success rate over all levels.
    pub success: f64,
    /// Success rate over the harder half of the levels.
    pub harder_half: f64,
    /// Mean best progress (0..1).
    pub progress: f64,
    /// Terminations, time-outs, lanes left.
    pub fell: u32,
    /// Time-outs.
    pub timed_out: u32,
    /// Lanes left.
    pub left_lane: u32,
    /// Per level: (difficulty, robots, success rate).
    pub by_level: Vec<(f32, u32, f64)>,
    /// MOVE's collapse metric of z_hat_c, for policies that output it.
    pub collapse: Option<f64>,
}

/// The summary of `cells` (one policy's levels of one row).
pub fn summarise(cells: &[Option<Cell>]) -> Summary {
    let present: Vec<(usize, &Cell)> =
        cells.iter().enumerate().filter_map(|(l, c)| c.as_ref().map(|c| (l, c))).collect();
    let rate = |s: u32, n: u32| if n == 0 { 0.0 } else { s as f64 / n as f64 };
    let sum = |f: fn(&Cell) -> u32, from: usize| {
        present.iter().filter(|(l, _)| *l >= from).map(|(_, c)| f(c)).sum::<u32>()
    };
    let half = cells.len() / 2;
    let robots = sum(|c| c.robots, 0);
    Summary {
        robots,
        success: rate(sum(|c| c.successes, 0), robots),
        harder_half: rate(sum(|c| c.successes, half), sum(|c| c.robots, half)),
        progress: if robots == 0 {
            0.0
        } else {
            present.iter().map(|(_, c)| c.progress_sum).sum::<f64>() / robots as f64
        },
        fell: sum(|c| c.fell, 0),
        timed_out: sum(|c| c.timed_out, 0),
        left_lane: sum(|c| c.left_lane, 0),
        by_level: present
            .iter()
            .map(|(_, c)| (c.difficulty, c.robots, rate(c.successes, c.robots)))
            .collect(),
        collapse: present
            .iter()
            .filter_map(|(_, c)| c.z_c.as_ref())
            .fold(None, |acc: Option<ZcMoments>, m| {
                let mut a = acc.unwrap_or_default();
                a.merge(m);
                Some(a)
            })
            .map(|m| m.collapse()),
    }
}

/// Reference numbers for a column of their own (`--paper FILE`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    /// Column title. Default "paper".
    #[serde(default = "paper_name")]
    pub name: String,
    /// Success rates by row.
    pub row: Vec<ReferenceRow>,
}

fn paper_name() -> String {
    "paper".into()
}

/// One reference number.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceRow {
    /// Skill as [`rows`] names it.
    pub skill: String,
    /// Direction as [`rows`] names it.
    pub direction: String,
    /// Success rate, 0..1.
    pub success: f64,
}

/// Loads `--paper FILE`; every entry must name a row of the paper's table (run or not).
pub fn load_reference(path: &Path, tc: &TableConfig) -> Result<Reference> {
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    let r: Reference =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let known = all_rows(tc);
    for (i, e) in r.row.iter().enumerate() {
        ensure!(
            known.iter().any(|k| k.skill == e.skill && k.direction == e.direction),
            "{}: row[{i}]: no row {:?} / {:?} (rows: {})",
            path.display(),
            e.skill,
            e.direction,
            known
                .iter()
                .map(|k| format!("{} / {}", k.skill, k.direction))
                .collect::<Vec<_>>()
                .join(", ")
        );
        ensure!(
            (0.0..=1.0).contains(&e.success),
            "{}: row[{i}].success must be in [0, 1]",
            path.display()
        );
    }
    Ok(r)
}

/// The report: the terminal table, and its JSON and CSV forms.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Robots per row.
    pub robots: usize,
    /// Seed.
    pub seed: u64,
    /// Harness settings.
    pub table: TableConfig,
    /// Columns: (name, sha256).
    pub policies: Vec<(String, String)>,
    /// Reference column name, if any.
    pub reference: Option<String>,
    /// Rows.
    pub rows: Vec<ReportRow>,
}

/// One row of the report.
#[derive(Debug, Serialize)]
pub struct ReportRow {
    /// Skill.
    pub skill: String,
    /// Command direction.
    pub direction: String,
    /// Terrain type.
    pub terrain: String,
    /// Per policy.
    pub results: Vec<Summary>,
    /// The reference number.
    pub reference: Option<f64>,
}

/// Builds the report of a whole (merged) run.
pub fn report(run: &TableRun, reference: Option<&Reference>) -> Report {
    let rows = rows(&run.table)
        .into_iter()
        .zip(&run.cells)
        .map(|(r, cells)| ReportRow {
            reference: reference
                .and_then(|f| {
                    f.row.iter().find(|e| e.skill == r.skill && e.direction == r.direction)
                })
                .map(|e| e.success),
            skill: r.skill.into(),
            direction: r.direction.into(),
            terrain: r.terrain.to_string(),
            results: cells.iter().map(|c| summarise(c)).collect(),
        })
        .collect();
    Report {
        robots: run.robots,
        seed: run.seed,
        table: run.table.clone(),
        policies: run.policies.iter().cloned().zip(run.digests.iter().cloned()).collect(),
        reference: reference.map(|r| r.name.clone()),
        rows,
    }
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// The table as the terminal shows it: success rates in the paper's layout, then the harder
/// half and the mean progress per row.
pub fn render(rep: &Report) -> String {
    let mut cols: Vec<String> = rep.policies.iter().map(|p| p.0.clone()).collect();
    if let Some(r) = &rep.reference {
        cols.push(r.clone());
    }
    let w = cols.iter().map(|c| c.len()).max().unwrap_or(0).max(8);
    let mut s = format!(
        "Table I: success rate ({} robots per row over {} levels, difficulty 0 to 1; {} s limit; seed {})\n",
        rep.robots, rep.table.levels, rep.table.time_limit_s, rep.seed
    );
    let head = |s: &mut String, title: &str| {
        s.push_str(&format!("\n{title:<26}{:<17}", "command"));
        for c in &cols {
            s.push_str(&format!(" {c:>w$}"));
        }
        s.push('\n');
    };
    // Each block of the terminal table: its title and how a cell prints.
    type Block<'a> = (&'a str, fn(&Summary) -> String);
    let mut blocks: Vec<Block> = vec![
        ("success", |x| pct(x.success)),
        ("harder half (success)", |x| pct(x.harder_half)),
        ("mean progress", |x| format!("{:.2}", x.progress)),
    ];
    if rep.rows.iter().any(|r| r.results.iter().any(|x| x.collapse.is_some())) {
        blocks.push(("collapse (std of z_c)", |x| {
            x.collapse.map(|c| format!("{c:.3}")).unwrap_or_else(|| "-".into())
        }));
    }
    for (bi, (title, f)) in blocks.iter().enumerate() {
        head(&mut s, title);
        for r in &rep.rows {
            s.push_str(&format!("{:<26}{:<17}", r.skill, r.direction));
            for x in &r.results {
                // No robot ran: the row does not apply to this policy (a teacher's camera rows).
                let cell = if x.robots == 0 { "n/a".into() } else { f(x) };
                s.push_str(&format!(" {cell:>w$}"));
            }
            if rep.reference.is_some() {
                let v = if bi == 0 {
                    r.reference.map(pct).unwrap_or_else(|| "-".into())
                } else {
                    "-".into()
                };
                s.push_str(&format!(" {v:>w$}"));
            }
            s.push('\n');
        }
    }
    s
}

/// The CSV form: one line per (row, policy).
pub fn csv(rep: &Report) -> String {
    let mut s = String::from(
        "skill,direction,terrain,policy,robots,success_rate,harder_half_success_rate,mean_progress,fell,timed_out,left_lane,collapse\n",
    );
    for r in &rep.rows {
        for (x, (name, _)) in r.results.iter().zip(&rep.policies) {
            let collapse = x.collapse.map(|c| format!("{c:.4}")).unwrap_or_default();
            if x.robots == 0 {
                // n/a: the row does not apply to this policy.
                s.push_str(&format!("{},{},{},{name},0,,,,,,,\n", r.skill, r.direction, r.terrain));
                continue;
            }
            s.push_str(&format!(
                "{},{},{},{},{},{:.4},{:.4},{:.4},{},{},{},{collapse}\n",
                r.skill,
                r.direction,
                r.terrain,
                name,
                x.robots,
                x.success,
                x.harder_half,
                x.progress,
                x.fell,
                x.timed_out,
                x.left_lane
            ));
        }
        if let (Some(name), Some(v)) = (&rep.reference, r.reference) {
            s.push_str(&format!(
                "{},{},{},{name},,{v:.4},,,,,,\n",
                r.skill, r.direction, r.terrain
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summaries_split_the_harder_half() {
        let cell = |l: usize, s: u32| {
            Some(Cell {
                difficulty: l as f32 / 3.0,
                robots: 10,
                successes: s,
                progress_sum: s as f64,
                ..Default::default()
            })
        };
        let sum = summarise(&[cell(0, 10), cell(1, 6), cell(2, 2), cell(3, 0)]);
        assert_eq!(sum.robots, 40);
        assert!((sum.success - 0.45).abs() < 1e-12 && (sum.harder_half - 0.1).abs() < 1e-12);
    }

    #[test]
    fn a_row_no_robot_ran_reads_n_a() {
        let tc = TableConfig { skills: vec!["Blind Crawl".into()], ..TableConfig::default() };
        let ran = Cell { robots: 10, successes: 7, ..Default::default() };
        let run = TableRun {
            policies: vec!["vision".into(), "teacher".into()],
            digests: vec!["a".into(), "b".into()],
            robots: 10,
            seed: 1,
            table: tc.clone(),
            shard: None,
            cells: vec![vec![vec![Some(ran); 1], vec![None; 1]]],
        };
        let rep = report(&run, None);
        let text = render(&rep);
        let line = text.lines().find(|l| l.starts_with("Blind Crawl")).unwrap();
        assert!(line.contains("70.0%") && line.trim_end().ends_with("n/a"), "{line}");
        let csv = csv(&rep);
        assert!(csv.lines().any(|l| l.ends_with("teacher,0,,,,,,,")), "{csv}");
    }

    #[test]
    fn the_shipped_paper_columns_parse_and_cover_every_row() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/reference");
        let tc = TableConfig::default();
        let columns = ["ours", "wo_cl", "wo_recon", "wo_ca", "baseline"];
        for c in columns {
            let path = dir.join(format!("move_table1_{c}.toml"));
            let r = load_reference(&path, &tc).unwrap();
            assert!(r.name.ends_with("(paper)"), "{c}: {}", r.name);
            for row in all_rows(&tc) {
                let e =
                    r.row.iter().filter(|e| e.skill == row.skill && e.direction == row.direction);
                let found: Vec<f64> = e.map(|e| e.success).collect();
                assert!(
                    found.len() == 1 && (0.0..=1.0).contains(&found[0]),
                    "{c}: {} {}: {found:?}",
                    row.skill,
                    row.direction
                );
            }
        }
        // The paper's headline: MOVE's High Jump, 99.7%.
        let ours = load_reference(&dir.join("move_table1_ours.toml"), &tc).unwrap();
        assert_eq!(ours.row[0].success, 0.997);
    }
}
