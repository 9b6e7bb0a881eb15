//! The built-in models: their contracts' sizes, their `--model` names, and naming the right model
//! (or the right variant) when a checkpoint is given with another's contract.
//!
//! Full-size checkpoints are never written here (the release's Faster R-CNN is 60M parameters,
//! 240 MB of f32): the checkpoints are crafted (`support`) from shape-reduced copies of the
//! contracts, every dimension capped at [`CAP`], written to a temporary directory. The cap keeps
//! the anchor counts that tell the two Faster R-CNN variants apart (4 / 16 against 3 / 12).

mod support;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use support::{tsv_keys, write_checkpoint, CraftTensor};
use weights_convert::{
    builtin_contracts, check, check_among, convert, read_checkpoint, Contract, Error,
    MismatchReport, Model,
};

const CAP: usize = 16;

const RELEASE: &str = "faster-rcnn-r101-fpn-kitti3class";
const STOCK: &str = "faster-rcnn-r101-fpn-kitti3class-stock";
const FORMER_STOCK: &str = "faster-rcnn-r101-fpn-3class";
const FPN: &str = "frustum-pointnet-release";
const PP: &str = "pointpillars-kitti-3class";

const RELEASE_TSV: &str =
    include_str!("../contracts/mmdet_faster_rcnn_r101_fpn_3class_release_keys.tsv");
const STOCK_TSV: &str = include_str!("../contracts/mmdet_faster_rcnn_r101_fpn_3class_keys.tsv");

/// The keys in which the release's 4-anchor RPN differs from the stock 3-anchor one, with the
/// first dimension in each (release, stock).
const RPN_KEYS: [(&str, usize, usize); 4] = [
    ("rpn_head.rpn_cls.weight", 4, 3),
    ("rpn_head.rpn_cls.bias", 4, 3),
    ("rpn_head.rpn_reg.weight", 16, 12),
    ("rpn_head.rpn_reg.bias", 16, 12),
];

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_weights_convert")
}

fn is_buffer(key: &str) -> bool {
    key.ends_with(".running_mean")
        || key.ends_with(".running_var")
        || key.ends_with(".num_batches_tracked")
}

/// The contract's keys with every dimension capped at `CAP`.
fn reduced(model: Model) -> Vec<(String, Vec<usize>)> {
    let c = model.contract();
    c.entries
        .iter()
        .map(|e| (e.key.clone(), e.shape.iter().map(|&d| d.min(CAP)).collect()))
        .collect()
}

fn to_tsv(keys: &[(String, Vec<usize>)]) -> String {
    keys.iter()
        .map(|(k, s)| {
            let d: Vec<String> = s.iter().map(usize::to_string).collect();
            format!("{k}\t[{}]\n", d.join(", "))
        })
        .collect()
}

/// Writes the reduced contract of `model` into `dir`; returns the file and the contract read
/// back through `contract_from_file` (so under the model's own name and description).
fn reduced_contract(dir: &Path, model: Model) -> (PathBuf, Contract) {
    let path = dir.join(format!("{}_reduced.tsv", model.cli_name()));
    std::fs::write(&path, to_tsv(&reduced(model))).unwrap();
    let c = model.contract_from_file(&path).unwrap();
    (path, c)
}

/// A checkpoint of these keys and shapes (each tensor its own storage, finite values).
fn craft(dir: &Path, file: &str, keys: &[(String, Vec<usize>)]) -> PathBuf {
    let tensors: Vec<CraftTensor> = keys
        .iter()
        .enumerate()
        .map(|(i, (k, s))| CraftTensor::f32(k, &i.to_string(), s))
        .collect();
    let path = dir.join(file);
    write_checkpoint(&path, &tensors, true);
    path
}

fn mismatch(err: Error) -> Box<MismatchReport> {
    match err {
        Error::Mismatch(r) => r,
        other => panic!("expected a key/shape mismatch, got: {other}"),
    }
}

fn parameters(keys: &[(String, Vec<usize>)]) -> u64 {
    keys.iter()
        .filter(|(k, _)| !is_buffer(k))
        .map(|(_, s)| s.iter().product::<usize>() as u64)
        .sum()
}

// ---------------------------------------------------------------- the contracts

#[test]
fn each_builtin_contract_has_the_stated_tensors_and_parameters() {
    // (model, --model name, tensors, trainable parameters, num_batches_tracked keys)
    let table = [
        (Model::PointPillarsKitti3Class, PP, 126, 4_834_888u64, 20),
        (
            Model::FasterRcnnR101FpnKitti3Class,
            RELEASE,
            654,
            60_351_844,
            104,
        ),
        (
            Model::FasterRcnnR101FpnKitti3ClassStock,
            STOCK,
            654,
            60_350_559,
            104,
        ),
        (Model::FrustumPointNetRelease, FPN, 299, 1_885_868, 44),
    ];
    assert_eq!(table.len(), Model::ALL.len(), "a model without a row here");
    for (model, name, tensors, params, nbt) in table {
        let c = model.contract();
        assert_eq!(c.name, name);
        assert_eq!(c.description, model.description());
        assert_eq!(c.num_tensors(), tensors, "{name}");
        assert_eq!(c.num_parameters(), params, "{name}");
        let counted = c
            .entries
            .iter()
            .filter(|e| e.key.ends_with(".num_batches_tracked"))
            .count();
        assert_eq!(counted, nbt, "{name}");
    }
    // the cached list is the models', in Model::ALL's order
    let names: Vec<&str> = builtin_contracts()
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    assert_eq!(names, [PP, RELEASE, STOCK, FPN]);

    let fpn = Model::FrustumPointNetRelease.contract();
    assert_eq!(
        fpn.get("seg_backbone.SA_modules.0.mlps.0.layer0.conv.weight")
            .unwrap()
            .shape,
        [32, 5, 1, 1],
        "5 input channels; the SA convs have a bias and a BN"
    );
    assert!(fpn
        .get("seg_backbone.SA_modules.0.mlps.0.layer0.conv.bias")
        .is_some());
    let d = Model::FrustumPointNetRelease.description();
    assert!(
        d.contains("Frustum PointNet") && d.contains("HybridLateCascadeFusion release"),
        "{d}"
    );
    let d = Model::FasterRcnnR101FpnKitti3Class.description();
    assert!(
        d.contains("HybridLateCascadeFusion release") && d.contains("4 anchors"),
        "{d}"
    );
    let d = Model::FasterRcnnR101FpnKitti3ClassStock.description();
    assert!(d.contains("stock 3 anchors"), "{d}");
}

#[test]
fn the_faster_rcnn_variants_differ_only_in_the_rpn_heads_anchor_count() {
    let release = tsv_keys(RELEASE_TSV);
    let stock = tsv_keys(STOCK_TSV);
    assert_eq!(release.len(), stock.len());
    let mut differing = Vec::new();
    for ((kr, sr), (ks, ss)) in release.iter().zip(&stock) {
        assert_eq!(kr, ks, "same keys, in the same order");
        if sr != ss {
            differing.push((kr.clone(), sr.clone(), ss.clone()));
        }
    }
    let want: Vec<(String, Vec<usize>, Vec<usize>)> = RPN_KEYS
        .iter()
        .map(|&(k, r, s)| {
            let tail: &[usize] = if k.ends_with(".weight") {
                &[256, 1, 1]
            } else {
                &[]
            };
            (
                k.to_string(),
                [&[r][..], tail].concat(),
                [&[s][..], tail].concat(),
            )
        })
        .collect();
    assert_eq!(differing, want);
    // 1285 = (4 - 3) * (256 + 1) + (16 - 12) * (256 + 1)
    assert_eq!(
        Model::FasterRcnnR101FpnKitti3Class
            .contract()
            .num_parameters()
            - Model::FasterRcnnR101FpnKitti3ClassStock
                .contract()
                .num_parameters(),
        1285
    );
}

// ---------------------------------------------------------------- names

#[test]
fn model_names_and_the_former_name_of_the_stock_faster_rcnn() {
    for m in Model::ALL {
        assert_eq!(Model::from_cli_name(m.cli_name()), Some(m));
    }
    assert_eq!(
        Model::from_cli_name(RELEASE),
        Some(Model::FasterRcnnR101FpnKitti3Class)
    );
    assert_eq!(
        Model::from_cli_name(STOCK),
        Some(Model::FasterRcnnR101FpnKitti3ClassStock)
    );
    assert_eq!(
        Model::from_cli_name(FORMER_STOCK),
        Some(Model::FasterRcnnR101FpnKitti3ClassStock),
        "the former name keeps meaning the stock 3-anchor model"
    );
    assert_eq!(
        Model::from_cli_name(FPN),
        Some(Model::FrustumPointNetRelease)
    );
    assert_eq!(Model::from_cli_name("faster-rcnn"), None);
    let all: HashSet<&str> = Model::ALL
        .iter()
        .flat_map(|m| std::iter::once(m.cli_name()).chain(m.aliases().iter().copied()))
        .collect();
    assert_eq!(all.len(), 5, "names and aliases are distinct");

    for flag in ["--help", "-h"] {
        let run = Command::new(bin()).arg(flag).output().unwrap();
        assert!(run.status.success());
        let help = String::from_utf8_lossy(&run.stdout);
        for name in [PP, RELEASE, STOCK, FPN, FORMER_STOCK] {
            assert!(help.contains(name), "{name} not in {flag}:\n{help}");
        }
        assert!(help.contains("alias"), "{flag}:\n{help}");
    }
    let run = Command::new(bin()).arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&run.stdout);
    assert!(
        help.contains(&format!(
            "{FORMER_STOCK}: alias of {STOCK} (its former name), still accepted"
        )),
        "{help}"
    );
    for m in Model::ALL {
        assert!(
            help.contains(&format!("{}: {}", m.cli_name(), m.description())),
            "{help}"
        );
    }

    let run = Command::new(bin())
        .args(["--model", "faster-rcnn", "a.pth", "b.safetensors"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    for name in [PP, RELEASE, STOCK, FPN] {
        assert!(stderr.contains(name), "{name} not in\n{stderr}");
    }
    assert!(
        stderr.contains(&format!("alias {FORMER_STOCK} for {STOCK}")),
        "{stderr}"
    );
}

// ---------------------------------------------------------------- the two Faster R-CNNs

#[test]
fn a_release_faster_rcnn_converts_under_its_contract_and_is_named_under_the_stock_one() {
    let dir = tempfile::tempdir().unwrap();
    let (_, release) = reduced_contract(dir.path(), Model::FasterRcnnR101FpnKitti3Class);
    let (stock_tsv, stock) = reduced_contract(dir.path(), Model::FasterRcnnR101FpnKitti3ClassStock);
    let (_, pp) = reduced_contract(dir.path(), Model::PointPillarsKitti3Class);
    let (_, fpn) = reduced_contract(dir.path(), Model::FrustumPointNetRelease);
    let known = [pp, release.clone(), stock.clone(), fpn];

    // the reduction keeps the two variants apart, in exactly the RPN keys
    let apart: Vec<&str> = release
        .entries
        .iter()
        .zip(&stock.entries)
        .filter(|(r, s)| r.shape != s.shape)
        .map(|(r, _)| r.key.as_str())
        .collect();
    assert_eq!(apart, RPN_KEYS.map(|k| k.0));

    let release_keys = reduced(Model::FasterRcnnR101FpnKitti3Class);
    let ckpt = craft(dir.path(), "release_frcnn.pth", &release_keys);
    let out = dir.path().join("release.safetensors");
    let summary = convert(&ckpt, &release, &out).unwrap();
    assert_eq!(summary.tensors, 654 - 104);
    assert_eq!(summary.dropped.len(), 104);
    assert_eq!(summary.parameters, parameters(&release_keys));
    assert_eq!(summary.metadata["model"], RELEASE);
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(
        st.tensor("rpn_head.rpn_cls.weight").unwrap().shape(),
        [4, CAP, 1, 1]
    );

    // under the stock contract: refused, the four RPN tensors listed, the release named
    let ck = read_checkpoint(&ckpt).unwrap();
    let r = mismatch(check_among(&ck, &stock, &known).unwrap_err());
    assert!(r.missing.is_empty() && r.unexpected.is_empty(), "{r}");
    let misshaped: Vec<(String, Vec<usize>, Vec<usize>)> = RPN_KEYS
        .iter()
        .map(|&(k, rel, sto)| {
            let tail: &[usize] = if k.ends_with(".weight") {
                &[CAP, 1, 1]
            } else {
                &[]
            };
            (
                k.to_string(),
                [&[sto][..], tail].concat(),
                [&[rel][..], tail].concat(),
            )
        })
        .collect();
    assert_eq!(r.misshaped, misshaped);
    assert_eq!(r.looks_like_models, [RELEASE]);
    let looks = r.looks_like.as_deref().unwrap();
    assert!(
        looks.starts_with(&format!(
            "this looks like {}, not {}",
            Model::FasterRcnnR101FpnKitti3Class.description(),
            Model::FasterRcnnR101FpnKitti3ClassStock.description()
        )),
        "{looks}"
    );
    assert!(
        looks
            .contains("its shapes fit 654 of that model's 654 keys, against 650 of this one's 654")
            && looks.contains("rpn_head.rpn_cls.weight is [4, 16, 1, 1], not [3, 16, 1, 1]")
            && looks.ends_with(&format!("(--model {RELEASE})")),
        "{looks}"
    );
    let msg = r.to_string();
    assert!(
        msg.contains("release_frcnn.pth") && msg.contains(looks),
        "{msg}"
    );

    // and the other way round: a stock checkpoint under the release contract names the stock one
    let stock_keys = reduced(Model::FasterRcnnR101FpnKitti3ClassStock);
    let stock_ckpt = craft(dir.path(), "stock_frcnn.pth", &stock_keys);
    let ck = read_checkpoint(&stock_ckpt).unwrap();
    let r = mismatch(check_among(&ck, &release, &known).unwrap_err());
    assert_eq!(r.misshaped.len(), 4);
    assert_eq!(r.looks_like_models, [STOCK]);
    assert!(
        r.looks_like.as_deref().unwrap().contains(&format!(
            "rpn_head.rpn_cls.weight is [3, {CAP}, 1, 1], not [4, {CAP}, 1, 1]"
        )),
        "{r}"
    );
    // each under its own contract is accepted
    assert!(check_among(&ck, &stock, &known).is_ok());

    // the former --model name still converts a stock checkpoint (under the stock contract)
    let out = dir.path().join("stock.safetensors");
    let run = Command::new(bin())
        .args(["--model", FORMER_STOCK, "--contract"])
        .arg(&stock_tsv)
        .arg(&stock_ckpt)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let bytes = std::fs::read(&out).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    assert_eq!(header.metadata().as_ref().unwrap()["model"], STOCK);
    // ... and refuses the release's, leaving no output
    let out = dir.path().join("refused.safetensors");
    let run = Command::new(bin())
        .args(["--model", FORMER_STOCK, "--contract"])
        .arg(&stock_tsv)
        .arg(&ckpt)
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("0 missing, 0 unexpected, 4 mis-shaped")
            && stderr
                .contains("rpn_head.rpn_reg.weight\texpected [12, 16, 1, 1], found [16, 16, 1, 1]"),
        "{stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn the_builtin_contracts_tell_the_faster_rcnn_variants_apart_by_the_rpn_head() {
    // The other tensors reduced, the RPN's at the release's full shapes: the built-in contracts
    // (no reduced copies) must name the variant from those four alone.
    let dir = tempfile::tempdir().unwrap();
    let full = Model::FasterRcnnR101FpnKitti3Class.contract();
    let keys: Vec<(String, Vec<usize>)> = reduced(Model::FasterRcnnR101FpnKitti3Class)
        .into_iter()
        .map(|(k, s)| {
            if k.starts_with("rpn_head.rpn_cls.") || k.starts_with("rpn_head.rpn_reg.") {
                let s = full.get(&k).unwrap().shape.clone();
                (k, s)
            } else {
                (k, s)
            }
        })
        .collect();
    assert_eq!(
        keys.iter()
            .find(|(k, _)| k == "rpn_head.rpn_reg.weight")
            .unwrap()
            .1,
        [16, 256, 1, 1]
    );
    let path = craft(dir.path(), "rpn_full.pth", &keys);
    let ck = read_checkpoint(&path).unwrap();

    let r = mismatch(check(&ck, &Model::FasterRcnnR101FpnKitti3ClassStock.contract()).unwrap_err());
    assert_eq!(r.looks_like_models, [RELEASE], "{r}");
    assert!(r
        .looks_like
        .as_deref()
        .unwrap()
        .contains("rpn_head.rpn_cls.weight is [4, 256, 1, 1], not [3, 256, 1, 1]"));
    // under its own (full-size) contract it is refused for its reduced tensors, naming nothing else
    let r = mismatch(check(&ck, &Model::FasterRcnnR101FpnKitti3Class.contract()).unwrap_err());
    assert!(!r.misshaped.is_empty());
    assert!(
        r.looks_like.is_none() && r.looks_like_models.is_empty(),
        "{r}"
    );
    // under another network's contract, the keys say Faster R-CNN and the RPN which one
    let r = mismatch(check(&ck, &Model::PointPillarsKitti3Class.contract()).unwrap_err());
    assert_eq!(r.looks_like_models, [RELEASE], "{r}");

    // through the binary, under the former name of the stock model
    let out = dir.path().join("out.safetensors");
    let run = Command::new(bin())
        .args(["--model", FORMER_STOCK])
        .arg(&path)
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains(&format!(
            "this looks like {}",
            Model::FasterRcnnR101FpnKitti3Class.description()
        )) && stderr.contains(&format!("(--model {RELEASE})")),
        "{stderr}"
    );
    assert!(!out.exists());
}

// ---------------------------------------------------------------- Frustum PointNet

#[test]
fn a_frustum_pointnet_converts_under_its_contract_and_is_named_under_pointpillars() {
    let dir = tempfile::tempdir().unwrap();
    let (fpn_tsv, fpn) = reduced_contract(dir.path(), Model::FrustumPointNetRelease);
    let keys = reduced(Model::FrustumPointNetRelease);
    let ckpt = craft(dir.path(), "frustum_pointnet.pth", &keys);
    let out = dir.path().join("fpn.safetensors");
    let summary = convert(&ckpt, &fpn, &out).unwrap();
    assert_eq!(summary.tensors, 299 - 44);
    assert_eq!(summary.parameters, parameters(&keys));
    assert_eq!(summary.metadata["model"], FPN);
    assert_eq!(
        summary.metadata["model_description"],
        Model::FrustumPointNetRelease.description()
    );

    // with the PointPillars contract: every key wrong, the Frustum PointNet named
    let ck = read_checkpoint(&ckpt).unwrap();
    let r = mismatch(check(&ck, &Model::PointPillarsKitti3Class.contract()).unwrap_err());
    assert_eq!(r.unexpected.len(), 299);
    assert_eq!(r.missing.len(), 126 - 20, "num_batches_tracked is optional");
    assert_eq!(r.looks_like_models, [FPN]);
    let looks = r.looks_like.as_deref().unwrap();
    assert!(
        looks.starts_with(&format!(
            "this looks like {} (keys seg_backbone.SA_modules...",
            Model::FrustumPointNetRelease.description()
        )) && looks.contains("not mmdet3d PointPillars")
            && looks.ends_with(&format!("(--model {FPN})")),
        "{looks}"
    );
    // with a Faster R-CNN's, the same
    let r = mismatch(check(&ck, &Model::FasterRcnnR101FpnKitti3Class.contract()).unwrap_err());
    assert_eq!(r.looks_like_models, [FPN]);

    // through the binary
    let out = dir.path().join("pp.safetensors");
    let run = Command::new(bin())
        .args(["--model", PP])
        .arg(&ckpt)
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("frustum_pointnet.pth")
            && stderr.contains(&format!(
                "this looks like {}",
                Model::FrustumPointNetRelease.description()
            )),
        "{stderr}"
    );
    assert!(!out.exists());
    let run = Command::new(bin())
        .args(["--model", FPN, "--contract"])
        .arg(&fpn_tsv)
        .arg(&ckpt)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    // the other way round: the real torch file of a (tiny) PointPillars under the Frustum
    // PointNet contract names PointPillars
    let tiny_pp = testdata::package_dir().join("tests/fixtures/tiny_pointpillars.pth");
    let ck = read_checkpoint(&tiny_pp).unwrap();
    let r = mismatch(check(&ck, &Model::FrustumPointNetRelease.contract()).unwrap_err());
    assert_eq!(r.looks_like_models, [PP], "{r}");
    assert!(r.looks_like.as_deref().unwrap().contains(&format!(
        "not {}",
        Model::FrustumPointNetRelease.description()
    )));
}

#[test]
fn a_checkpoint_of_no_known_model_names_none() {
    let dir = tempfile::tempdir().unwrap();
    let keys: Vec<(String, Vec<usize>)> = (0..8)
        .map(|i| (format!("yolo.layer{i}.weight"), vec![2, 2]))
        .collect();
    let ck = read_checkpoint(craft(dir.path(), "yolo.pth", &keys)).unwrap();
    for m in Model::ALL {
        let r = mismatch(check(&ck, &m.contract()).unwrap_err());
        assert!(r.looks_like_models.is_empty(), "{r}");
        assert!(
            r.looks_like
                .as_deref()
                .unwrap()
                .starts_with("this looks like none of the known models (keys yolo.layer0..."),
            "{r}"
        );
    }
}
