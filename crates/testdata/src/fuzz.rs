//! A seeded mutation fuzzer on stable Rust, for the parsers of hostile files: real seed files are
//! mutated (bytes, tokens, lines, numbers, splices), each case runs under `catch_unwind`, and a
//! per-parser check judges the answer (an error must name the file and the right line; an accepted
//! input must be read exactly). Reproducible: case `i` of seed `s` is always the same input.
//!
//! `HLCF_FUZZ_CASES` (cases per target, default: the test's smoke count) and `HLCF_FUZZ_SEED`
//! (default 1) set a campaign; failing inputs are written to `HLCF_FUZZ_CRASH_DIR` when it is set.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::time::Instant;

/// Cases per target: `HLCF_FUZZ_CASES`, else `smoke`.
pub fn cases(smoke: u64) -> u64 {
    match std::env::var("HLCF_FUZZ_CASES") {
        Ok(v) => v.trim().parse().unwrap_or_else(|_| panic!("HLCF_FUZZ_CASES='{v}' is not a number")),
        Err(_) => smoke,
    }
}

/// The campaign's seed: `HLCF_FUZZ_SEED`, else 1.
pub fn seed() -> u64 {
    match std::env::var("HLCF_FUZZ_SEED") {
        Ok(v) => v.trim().parse().unwrap_or_else(|_| panic!("HLCF_FUZZ_SEED='{v}' is not a number")),
        Err(_) => 1,
    }
}

/// Tokens that break parsers: special and boundary numbers, separators, odd whitespace, non-UTF-8.
pub const HOSTILE: &[&str] = &[
    "nan", "NaN", "-nan", "inf", "-inf", "+inf", "infinity", "-Infinity", "1e309", "-1e309", "1e308", "1e300",
    "-1e300", "4.9e-324", "1e-320", "-0", "-0.0", "0", "1", "-1", "+1", ".5", "5.", "1e", "e5", "0x10", "1_0", "1,5",
    "2147483647", "2147483648", "-2147483649", "4294967296", "18446744073709551616", "99999999999999999999999999",
    "-10", "-1000", "3.4e38", "1e30", "10000", "10000.001", "", " ", "  ", "\t", "\n", "\r\n", "\r", ":", "::", "=",
    "#", "[", "]", "[]", "{", "\"", "'", "\u{a0}", "\u{2028}", "\u{3000}", "\u{feff}", "é", "\0", "\\", "/",
];

/// One failure of a target: a panic or a wrong answer, with the input that caused it.
pub struct Failure {
    pub case: u64,
    pub what: String,
    pub input: Vec<u8>,
}

/// What a run did.
pub struct Report {
    pub target: String,
    pub cases: u64,
    pub secs: f64,
    pub failures: Vec<Failure>,
    pub total_failures: u64,
}

impl Report {
    /// Print the counts; panic (failing the test) with the first failures if there are any.
    pub fn assert_clean(&self) {
        eprintln!(
            "fuzz {}: {} cases in {:.1} s ({:.0}/s), {} failures (seed {})",
            self.target,
            self.cases,
            self.secs,
            self.cases as f64 / self.secs.max(1e-9),
            self.total_failures,
            seed()
        );
        if self.failures.is_empty() {
            return;
        }
        let mut msg = format!("fuzz {}: {} failing cases; the first:\n", self.target, self.total_failures);
        for f in self.failures.iter().take(5) {
            let shown: String = String::from_utf8_lossy(&f.input[..f.input.len().min(400)]).escape_debug().collect();
            msg.push_str(&format!("case {}: {}\n  input ({} bytes): \"{}\"\n", f.case, f.what, f.input.len(), shown));
        }
        panic!("{msg}");
    }
}

/// Whether the input is text (mutated by tokens and lines) or a binary record file.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Text,
    /// Little-endian f32 records: aligned special floats, truncation at any byte.
    F32Records,
}

/// Run `check` on `cases` mutated inputs. `check` returns `Err(why)` for a wrong answer; a panic
/// inside it (the parser's) is a failure too. `dict`: extra tokens of the format (keys, names).
pub fn run(target: &str, kind: Kind, seeds: &[Vec<u8>], dict: &[&str], cases: u64, check: impl Fn(&[u8]) -> Result<(), String>) -> Report {
    assert!(!seeds.is_empty(), "fuzz {target}: no seed inputs");
    let crash_dir = std::env::var_os("HLCF_FUZZ_CRASH_DIR").map(PathBuf::from);
    let base = seed() ^ fnv(target.as_bytes());
    let t0 = Instant::now();
    let mut failures = Vec::new();
    let mut total_failures = 0;
    for case in 0..cases {
        // One generator per case: case `i` is reproducible on its own.
        let mut rng = StdRng::seed_from_u64(base.wrapping_add(case.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
        let input = mutate(&mut rng, kind, seeds, dict);
        let what = match catch_unwind(AssertUnwindSafe(|| check(&input))) {
            Ok(Ok(())) => continue,
            Ok(Err(why)) => why,
            Err(payload) => {
                let m = payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "(non-string payload)".into());
                format!("panic: {m}")
            }
        };
        total_failures += 1;
        if let Some(dir) = &crash_dir {
            let _ = std::fs::create_dir_all(dir);
            let _ = std::fs::write(dir.join(format!("{target}-{}-{case}.bin", seed())), &input);
        }
        if failures.len() < 20 {
            failures.push(Failure { case, what, input });
        }
    }
    Report { target: target.to_string(), cases, secs: t0.elapsed().as_secs_f64(), failures, total_failures }
}

fn fnv(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x100_0000_01b3))
}

/// Inputs are capped so that repetition cannot grow them without bound.
const MAX_LEN: usize = 1 << 17;

fn mutate(rng: &mut StdRng, kind: Kind, seeds: &[Vec<u8>], dict: &[&str]) -> Vec<u8> {
    let mut b = seeds[rng.random_range(0..seeds.len())].clone();
    // Mostly a few stacked mutations; sometimes none (the seed itself must pass) or many.
    let n = match rng.random_range(0..20) {
        0 => 0,
        1 => rng.random_range(8..32),
        _ => rng.random_range(1..5),
    };
    for _ in 0..n {
        match kind {
            Kind::Text => mutate_text(rng, &mut b, seeds, dict),
            Kind::F32Records => mutate_records(rng, &mut b, seeds),
        }
        b.truncate(MAX_LEN);
    }
    b
}

fn token<'a>(rng: &mut StdRng, dict: &[&'a str]) -> &'a str {
    if !dict.is_empty() && rng.random_bool(0.4) {
        dict[rng.random_range(0..dict.len())]
    } else {
        HOSTILE[rng.random_range(0..HOSTILE.len())]
    }
}

/// Spans of non-whitespace bytes.
fn tokens(b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &c) in b.iter().enumerate() {
        let ws = c.is_ascii_whitespace();
        match (start, ws) {
            (None, false) => start = Some(i),
            (Some(s), true) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, b.len()));
    }
    out
}

/// Line spans including their `\n`.
fn lines(b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut s = 0;
    for (i, &c) in b.iter().enumerate() {
        if c == b'\n' {
            out.push((s, i + 1));
            s = i + 1;
        }
    }
    if s < b.len() {
        out.push((s, b.len()));
    }
    out
}

fn number_variant(rng: &mut StdRng, tok: &str) -> String {
    let v: f64 = tok.parse().unwrap_or(1.0);
    match rng.random_range(0..8) {
        0 => format!("{}", -v),
        1 => format!("{:e}", v * 1e300),
        2 => format!("{:e}", v * 1e-300),
        3 => format!("{}", v + rng.random_range(-3.0..3.0)),
        4 => format!("{}", v.trunc()),
        5 => format!("{tok}{tok}"),
        6 => format!("{}", rng.random::<i64>()),
        _ => tok.chars().rev().collect(),
    }
}

fn mutate_text(rng: &mut StdRng, b: &mut Vec<u8>, seeds: &[Vec<u8>], dict: &[&str]) {
    let len = b.len();
    let pos = |rng: &mut StdRng| if len == 0 { 0 } else { rng.random_range(0..=len) };
    match rng.random_range(0..13) {
        // A byte changed, bit-flipped, or a random byte inserted (non-UTF-8 included).
        0 if len > 0 => {
            let i = rng.random_range(0..len);
            b[i] ^= 1 << rng.random_range(0..8);
        }
        1 => {
            let i = pos(rng);
            b.insert(i, rng.random());
        }
        // A token inserted anywhere, or replacing a whole token.
        2 => {
            let i = pos(rng);
            let t = token(rng, dict);
            b.splice(i..i, t.bytes());
        }
        3 | 4 => {
            let toks = tokens(b);
            if toks.is_empty() {
                return;
            }
            let (s, e) = toks[rng.random_range(0..toks.len())];
            let new = if rng.random_bool(0.5) {
                number_variant(rng, std::str::from_utf8(&b[s..e]).unwrap_or("1"))
            } else {
                token(rng, dict).to_string()
            };
            b.splice(s..e, new.bytes());
        }
        // A token removed, or one duplicated.
        5 => {
            let toks = tokens(b);
            if toks.is_empty() {
                return;
            }
            let (s, e) = toks[rng.random_range(0..toks.len())];
            if rng.random_bool(0.5) {
                b.drain(s..e);
            } else {
                let t = b[s..e].to_vec();
                b.splice(e..e, std::iter::once(b' ').chain(t));
            }
        }
        // Lines: deleted, duplicated, swapped.
        6 | 7 => {
            let ls = lines(b);
            if ls.is_empty() {
                return;
            }
            let (s, e) = ls[rng.random_range(0..ls.len())];
            match rng.random_range(0..3) {
                0 => {
                    b.drain(s..e);
                }
                1 => {
                    let l = b[s..e].to_vec();
                    let at = ls[rng.random_range(0..ls.len())].0;
                    b.splice(at..at, l);
                }
                _ => {
                    let (s2, e2) = ls[rng.random_range(0..ls.len())];
                    if (s2, e2) != (s, e) {
                        let (a, c) = if s < s2 { ((s, e), (s2, e2)) } else { ((s2, e2), (s, e)) };
                        let mut out = b[..a.0].to_vec();
                        out.extend_from_slice(&b[c.0..c.1]);
                        out.extend_from_slice(&b[a.1..c.0]);
                        out.extend_from_slice(&b[a.0..a.1]);
                        out.extend_from_slice(&b[c.1..]);
                        *b = out;
                    }
                }
            }
        }
        // A range deleted; truncation.
        8 if len > 0 => {
            let s = rng.random_range(0..len);
            let e = (s + rng.random_range(1..16)).min(len);
            b.drain(s..e);
        }
        9 => {
            let at = pos(rng);
            b.truncate(at);
        }
        // A chunk of another seed spliced in.
        10 => {
            let other = &seeds[rng.random_range(0..seeds.len())];
            if other.is_empty() {
                return;
            }
            let s = rng.random_range(0..other.len());
            let e = (s + rng.random_range(1..200)).min(other.len());
            let chunk = other[s..e].to_vec();
            let i = pos(rng);
            b.splice(i..i, chunk);
        }
        // A chunk repeated (long lines, many lines).
        11 if len > 0 => {
            let s = rng.random_range(0..len);
            let e = (s + rng.random_range(1..64)).min(len);
            let chunk = b[s..e].to_vec();
            let times = rng.random_range(2..200);
            let rep: Vec<u8> = chunk.iter().copied().cycle().take(chunk.len() * times).collect();
            b.splice(e..e, rep);
        }
        // Line endings and whitespace changed.
        _ => {
            let from = [b'\n', b' ', b'\t'][rng.random_range(0..3)];
            let to: &[u8] = [&b"\r\n"[..], b"\r", b"\t", b"  ", b"\n\n", b" \n", b"\xc2\xa0"][rng.random_range(0..7)];
            if let Some(i) = (0..len).filter(|&i| b[i] == from).nth(rng.random_range(0..8)) {
                b.splice(i..i + 1, to.iter().copied());
            }
        }
    }
}

const SPECIAL_F32: [f32; 14] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::MAX,
    f32::MIN,
    1e30,
    10_000.0,
    10_000.001,
    -10_000.0,
    -10_000.001,
    1e-45,
    -0.0,
    0.0,
    255.0,
];

fn mutate_records(rng: &mut StdRng, b: &mut Vec<u8>, seeds: &[Vec<u8>]) {
    let len = b.len();
    match rng.random_range(0..8) {
        // An aligned value set to a special float (or a signalling NaN bit pattern).
        0..=2 if len >= 4 => {
            let i = rng.random_range(0..len / 4) * 4;
            let v = if rng.random_bool(0.1) { f32::from_bits(0x7f80_0001) } else { SPECIAL_F32[rng.random_range(0..SPECIAL_F32.len())] };
            b[i..i + 4].copy_from_slice(&v.to_le_bytes());
        }
        3 if len > 0 => {
            let i = rng.random_range(0..len);
            b[i] ^= 1 << rng.random_range(0..8);
        }
        // Truncated at any byte, or a few bytes appended or removed.
        4 => {
            let at = if len == 0 { 0 } else { rng.random_range(0..=len) };
            b.truncate(at);
        }
        5 => {
            let n = rng.random_range(1..20);
            b.extend((0..n).map(|_| rng.random::<u8>()));
        }
        6 if len > 0 => {
            let s = rng.random_range(0..len);
            let e = (s + rng.random_range(1..8)).min(len);
            b.drain(s..e);
        }
        // A chunk of another seed at an unaligned offset.
        _ => {
            let other = &seeds[rng.random_range(0..seeds.len())];
            if other.is_empty() {
                return;
            }
            let s = rng.random_range(0..other.len());
            let e = (s + rng.random_range(1..100)).min(other.len());
            let chunk = other[s..e].to_vec();
            let i = if len == 0 { 0 } else { rng.random_range(0..=len) };
            b.splice(i..i, chunk);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cases_are_reproducible_and_varied() {
        let seeds = vec![b"Car 0.00 0 -1.44 470.09 178.30\nPed 1 2 3\n".to_vec()];
        let gen = |case: u64| {
            let mut rng = StdRng::seed_from_u64(7u64.wrapping_add(case.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
            mutate(&mut rng, Kind::Text, &seeds, &["Car"])
        };
        assert_eq!(gen(3), gen(3));
        let distinct: std::collections::HashSet<Vec<u8>> = (0..200).map(gen).collect();
        assert!(distinct.len() > 150, "only {} distinct inputs of 200", distinct.len());
    }

    #[test]
    fn panics_and_wrong_answers_are_failures() {
        let seeds = vec![b"12".to_vec()];
        let r = run("selftest", Kind::Text, &seeds, &[], 50, |b| {
            if b.len() > 3 {
                panic!("too long");
            }
            if b.is_empty() {
                return Err("empty".into());
            }
            Ok(())
        });
        assert!(r.total_failures > 0 && r.failures.iter().any(|f| f.what.contains("panic: too long")));
        assert!(r.failures.iter().all(|f| f.input.len() > 3 || f.input.is_empty()));
    }
}
