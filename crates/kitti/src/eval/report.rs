//! The printed table, and the TSV tables of AP that the devkit's numbers are kept in.

use super::*;
use std::fmt::Write;

/// The familiar table: per class and overlap set, one line per metric with easy / moderate /
/// hard for AP_R11 and AP_R40.
pub fn format_table(rows: &[ApRow]) -> String {
    let mut s = String::new();
    let mut groups: Vec<(Class, OverlapSet)> = Vec::new();
    for r in rows {
        if !groups.contains(&(r.class, r.overlap)) {
            groups.push((r.class, r.overlap));
        }
    }
    for (class, set) in groups {
        let _ = writeln!(s, "{:<22}{:>30}{:>30}", format!("{} ({})", class.name(), set.name()), "AP_R11", "AP_R40");
        let _ = writeln!(
            s,
            "{:<22}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}",
            "", "easy", "moderate", "hard", "easy", "moderate", "hard"
        );
        for metric in Metric::ALL {
            let mine: Vec<&ApRow> =
                rows.iter().filter(|r| r.class == class && r.overlap == set && r.metric == metric).collect();
            if mine.is_empty() {
                continue;
            }
            let _ = write!(s, "{:<22}", format!("  {:<5}@{:.2}", metric.name(), mine[0].min_overlap));
            for d in Difficulty::ALL {
                match mine.iter().find(|r| r.difficulty == d) {
                    Some(r) => {
                        let _ = write!(s, "{:>10.4}", r.ap_r11);
                    }
                    None => s.push_str(&format!("{:>10}", "-")),
                }
            }
            for d in Difficulty::ALL {
                match mine.iter().find(|r| r.difficulty == d) {
                    Some(r) => {
                        let _ = write!(s, "{:>10.4}", r.ap_r40);
                    }
                    None => s.push_str(&format!("{:>10}", "-")),
                }
            }
            s.push('\n');
        }
        s.push('\n');
    }
    s
}

/// A row of a TSV table `class metric difficulty ap_r11 ap_r40` (header line first), as in
/// `expected_ap/*.tsv`; such tables are for the strict overlap set.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpectedRow {
    pub class: Class,
    pub metric: Metric,
    pub difficulty: Difficulty,
    pub ap_r11: f64,
    pub ap_r40: f64,
}

/// Parse such a table; errors name the file and line.
pub fn parse_expected_tsv(text: &str, path: &Path) -> Result<Vec<ExpectedRow>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let t: Vec<&str> = line.split('\t').map(str::trim).collect();
        if line.trim().is_empty() || (i == 0 && t.first() == Some(&"class")) {
            continue;
        }
        if t.len() != 5 {
            return Err(Error::line(path, ln, format!("{} columns, expected 5", t.len())));
        }
        let class = EVAL_CLASSES
            .into_iter()
            .find(|c| c.name() == t[0])
            .ok_or_else(|| Error::line(path, ln, format!("unknown class '{}'", t[0])))?;
        let metric =
            Metric::from_name(t[1]).ok_or_else(|| Error::line(path, ln, format!("unknown metric '{}'", t[1])))?;
        let difficulty = Difficulty::from_name(t[2])
            .ok_or_else(|| Error::line(path, ln, format!("unknown difficulty '{}'", t[2])))?;
        let num = |k: usize| match t[k].parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(Error::line(path, ln, format!("'{}' is not finite", t[k]))),
            Err(_) => Err(Error::line(path, ln, format!("'{}' is not a number", t[k]))),
        };
        out.push(ExpectedRow { class, metric, difficulty, ap_r11: num(3)?, ap_r40: num(4)? });
    }
    Ok(out)
}

/// Compare the strict rows with a table: the same set of rows and every AP within `tol`.
/// Returns the largest difference, or a message listing every disagreement.
pub fn compare_expected(rows: &[ApRow], expected: &[ExpectedRow], tol: f64) -> std::result::Result<f64, String> {
    let strict: Vec<&ApRow> = rows.iter().filter(|r| r.overlap == OverlapSet::Strict).collect();
    let mut problems = Vec::new();
    let mut worst = 0.0f64;
    for e in expected {
        let name = format!("{} {} {}", e.class.name(), e.metric.name(), e.difficulty.name());
        match strict.iter().find(|r| r.class == e.class && r.metric == e.metric && r.difficulty == e.difficulty) {
            None => problems.push(format!("{name}: expected, not evaluated")),
            Some(r) => {
                for (what, got, want) in [("ap_r11", r.ap_r11, e.ap_r11), ("ap_r40", r.ap_r40, e.ap_r40)] {
                    let d = (got - want).abs();
                    worst = worst.max(if d.is_nan() { f64::INFINITY } else { d });
                    if d.is_nan() || d > tol {
                        problems.push(format!("{name} {what}: got {got:.4}, expected {want:.4}"));
                    }
                }
            }
        }
    }
    for r in &strict {
        if !expected.iter().any(|e| e.class == r.class && e.metric == r.metric && e.difficulty == r.difficulty) {
            problems.push(format!(
                "{} {} {}: evaluated, not expected",
                r.class.name(),
                r.metric.name(),
                r.difficulty.name()
            ));
        }
    }
    if problems.is_empty() {
        Ok(worst)
    } else {
        Err(problems.join("\n"))
    }
}
