//! Fuzzing the fusion configuration (TOML files and `--set key=value`) with mutated real configs
//! (testdata::fuzz): never a panic; an accepted config passes its own range checks and prints as
//! TOML that reads back the same; an error names the file (and TOML's line) or the key.
//!
//! The normal tests run a short smoke campaign. A long one:
//!
//! ```sh
//! HLCF_FUZZ_CASES=1000000 HLCF_FUZZ_SEED=7 HLCF_FUZZ_CRASH_DIR=/tmp/hlcf-fuzz \
//!   nice -n 10 cargo test --release -p hlcf-fusion --test fuzz_config -- --nocapture
//! ```

use fusion::config::FusionConfig;
use testdata::fuzz::{self, Kind};

const SMOKE: u64 = 5000;

/// The module documentation's example, as a user would write it.
const DOC_EXAMPLE: &str = r#"[modules]
matching = true
semantic = true
recovery = true

[matching]
tau_b = 0.5
use_right = true
unmatched = "keep_downweighted"
unmatched_min_score = 0.0
unmatched_weight = 0.5

[lidar]
score_thresholds = [0.2, 0.3, 0.3]
score_map = "as_is"
exp_k = 10.0
score_min = 0.0
score_max = 187.0

[rgb]
score_thresholds = [0.4, 0.4, 0.5]
score_map = "min_max"

[semantic]
prior = 0.3333333333333333

[recovery]
enlarge = 0.05
p_min = 10
tau_r = 0.3
class_gate = true
max_pair_cost = 40.0
clamp_projection = false
"#;

const KEYS: &[&str] = &[
    "modules", "matching", "semantic", "recovery", "lidar", "rgb", "tau_b", "use_right", "unmatched", "remove",
    "keep_downweighted", "unmatched_min_score", "unmatched_weight", "score_thresholds", "score_map", "as_is", "exp",
    "min_max", "exp_k", "score_min", "score_max", "prior", "enlarge", "p_min", "tau_r", "class_gate", "max_pair_cost",
    "clamp_projection", "relabel", "true", "false", "=", "[", "]", "[[", "]]", ",", ".", "\"", "'''", "#", "{", "}", "-1",
    "18446744073709551616", "1.0", "nan", "inf", "-inf", "1e400",
];

/// An accepted configuration is valid, and prints as TOML that reads back the same.
fn check_accepted(cfg: &FusionConfig) -> Result<(), String> {
    cfg.validate().map_err(|e| format!("accepted, but its own checks refuse it: {e}"))?;
    let text = cfg.to_toml_string();
    match FusionConfig::from_toml_str(&text) {
        Ok(back) if &back == cfg => Ok(()),
        Ok(back) => Err(format!("printed config reads back differently:\n{text}\n{back:?}\nvs {cfg:?}")),
        Err(e) => Err(format!("printed config does not read back: {e}\n{text}")),
    }
}

fn check_toml(bytes: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    match FusionConfig::from_toml_str(&text) {
        Ok(cfg) => check_accepted(&cfg),
        // A TOML or type error: where in the text; a range error: the key.
        Err(e) if e.0.starts_with("fusion config: TOML parse error at line ") => Ok(()),
        Err(e) if is_key_error(&e.0) => Ok(()),
        Err(e) => Err(format!("error names neither a line nor a key: {e}")),
    }
}

/// `section.key: why`, from the range checks.
fn is_key_error(msg: &str) -> bool {
    let Some((key, why)) = msg.split_once(": ") else { return false };
    let mut parts = key.split('.');
    let section = parts.next().unwrap_or("");
    ["matching", "semantic", "recovery", "lidar", "rgb"].contains(&section)
        && parts.next().is_some_and(|k| KEYS.contains(&k))
        && !why.is_empty()
}

#[test]
fn fuzz_config_files() {
    let seeds: Vec<Vec<u8>> = [
        DOC_EXAMPLE.to_string(),
        FusionConfig::default().to_toml_string(),
        FusionConfig::paper().to_toml_string(),
        "[matching]\nunmatched = \"remove\"\n".to_string(),
        "[lidar]\nscore_map = \"exp\"\nexp_k = 5.0\n[rgb]\nscore_thresholds = [0.1, 0.2, 0.3]\n".to_string(),
        String::new(),
    ]
    .into_iter()
    .map(String::into_bytes)
    .collect();
    fuzz::run("config_toml", Kind::Text, &seeds, KEYS, fuzz::cases(SMOKE), check_toml).assert_clean();
}

/// From a file, every error starts with the file's name (a twentieth of the cases: each writes a file).
#[test]
fn fuzz_config_files_read_from_disk() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("fuse.toml");
    let seeds = vec![DOC_EXAMPLE.as_bytes().to_vec(), FusionConfig::paper().to_toml_string().into_bytes()];
    let check = |bytes: &[u8]| {
        std::fs::write(&path, bytes).unwrap();
        let name = format!("{}: ", path.display());
        match FusionConfig::from_file(&path) {
            Ok(cfg) => check_accepted(&cfg),
            Err(e) if e.0.starts_with(&format!("{name}TOML parse error at line ")) => Ok(()),
            Err(e) if e.0.starts_with(&format!("{name}cannot read")) && std::str::from_utf8(bytes).is_err() => Ok(()),
            Err(e) if e.0.strip_prefix(&name).is_some_and(is_key_error) => Ok(()),
            Err(e) => Err(format!("error does not name the file and a line or key: {e}")),
        }
    };
    fuzz::run("config_file", Kind::Text, &seeds, KEYS, fuzz::cases(SMOKE) / 20, check).assert_clean();
}

fn check_set(bytes: &[u8]) -> Result<(), String> {
    let assignment = String::from_utf8_lossy(bytes);
    let mut cfg = FusionConfig::default();
    match cfg.set(&assignment) {
        Ok(()) => check_accepted(&cfg),
        // A refused override leaves the configuration as it was.
        Err(_) if cfg != FusionConfig::default() => Err("a refused --set changed the configuration".into()),
        Err(e) if e.0.starts_with("--set ") => Ok(()),
        Err(e) => Err(format!("error does not name the --set: {e}")),
    }
}

#[test]
fn fuzz_set_overrides() {
    let seeds: Vec<Vec<u8>> = [
        "matching.tau_b=0.6",
        "matching.unmatched=remove",
        "rgb.score_thresholds=[0.4,0.4,0.7]",
        "modules.semantic=false",
        "lidar.score_map=exp",
        "lidar.exp_k=20",
        "lidar.score_min=0.25",
        "recovery.max_pair_cost=30",
        "recovery.p_min=5",
        "semantic.prior=0.5",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    fuzz::run("config_set", Kind::Text, &seeds, KEYS, fuzz::cases(SMOKE), check_set).assert_clean();
}

/// Found while writing the checks above: a NaN `score_min` alone passed (then `hlcf fuse` filled `score_max`
/// from the set and every calibrated score became 1), and a NaN `exp_k` passed with `as_is`
/// (then `--set lidar.score_map=exp` made every score NaN).
#[test]
fn non_finite_score_ranges_are_refused_alone() {
    for (toml, key) in [
        ("[lidar]\nscore_min = nan\n", "lidar.score_min: must be finite"),
        ("[rgb]\nscore_max = inf\n", "rgb.score_max: must be finite"),
        ("[lidar]\nexp_k = nan\n", "lidar.exp_k: must be finite and > 0"),
        ("[rgb]\nscore_map = \"as_is\"\nexp_k = 0.0\n", "rgb.exp_k: must be finite and > 0"),
    ] {
        let e = FusionConfig::from_toml_str(toml).expect_err(toml);
        assert_eq!(e.0, key, "{toml}");
    }
    let mut c = FusionConfig::default();
    let e = c.set("lidar.score_min=nan").unwrap_err();
    assert!(e.0.starts_with("--set lidar.score_min=nan: lidar.score_min: must be finite"), "{e}");
    assert_eq!(c, FusionConfig::default());
}
